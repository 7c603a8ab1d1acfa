"""T2H message contract: messages (:mod:`schemas.messages`), wire codec (:mod:`schemas.codec`)
and key expressions (:mod:`schemas.keys`). No I/O here."""
from .codec import DecodeError, Message, decode, encode
from .messages import *  # noqa: F401,F403
from .messages import Header
