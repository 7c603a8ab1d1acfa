"""T2H message contract: messages (:mod:`t2h.schemas.messages`), wire codec (:mod:`t2h.schemas.codec`)
and key expressions (:mod:`t2h.schemas.keys`). No I/O here."""
from .codec import DecodeError, Message, decode, encode
from .messages import *  # noqa: F401,F403
from .messages import ALL_MESSAGES, Header

__all__ = ["DecodeError", "Message", "decode", "encode", "Header", "ALL_MESSAGES"]
