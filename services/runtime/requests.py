"""Requests that change a service's behaviour (calibrate, E-stop, autonomy on/off), served once.

Every request key is served twice: a subscriber for fire-and-forget requests (the controller's B
button, a console button) and a queryable for clients that want the answer (``t2h calibrate``,
``t2h commander estop``). :class:`Requests` reads both from the service's loop and hands out one
:class:`Request` per request, already decoded: a bad payload is counted and logged like any other
(and a query with one gets an error reply), an empty query is a status query (``msg is None``).
A query is answered with :meth:`Request.reply`, right away or later (the haptics service answers
when the calibration has finished); a request that was not a query ignores the reply.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Generic, TypeVar

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, Message, checked_bytes, decode

if TYPE_CHECKING:
    from .service import Service

M = TypeVar("M", bound=Message)


class Request(Generic[M]):
    """One request: ``msg`` (None = an empty query, i.e. "what is your state?") and how to answer."""

    __slots__ = ("msg", "key", "_query")

    def __init__(self, msg: M | None, key: str, query: Any = None):
        self.msg = msg
        self.key = key
        self._query = query

    @property
    def is_query(self) -> bool:
        return self._query is not None

    @property
    def answered(self) -> bool:
        return self._query is None

    def reply(self, msg: Message) -> None:
        """Answer the query with ``msg`` (no-op for a subscriber request or an answered query)."""
        q, self._query = self._query, None
        if q is not None:
            try:
                q.reply(self.key, msg.encode())
            finally:
                q.drop()

    def fail(self, text: str) -> None:
        q, self._query = self._query, None
        if q is not None:
            try:
                q.reply_err(text.encode()[:500])
            finally:
                q.drop()


class Requests(Generic[M]):
    """Subscriber + queryable on one request key (see the module docstring)."""

    def __init__(self, service: "Service", key: str, model: type[M], depth: int = 16):
        self.service = service
        self.key = key
        self.model = model
        self._sub = service.subscribe(key, model, keys.REQUEST)
        self._queryable = service.queryable(key, depth)

    def take(self) -> list[Request[M]]:
        """Every request that arrived since the last call: published ones first, then queries."""
        out: list[Request[M]] = [Request(rec.msg, self.key) for rec in self._sub.take()]
        while True:
            q = self._queryable.try_recv()
            if q is None:
                break
            self.service.counters.inc("msgs_in")
            if q.payload is None or len(q.payload) == 0:
                out.append(Request(None, self.key, q))
                continue
            try:
                msg = decode(checked_bytes(q.payload, self.model), self.model)  # bounded before the copy
            except DecodeError as exc:
                self.service.decode_error(self.key, exc)
                Request(None, self.key, q).fail(f"bad {self.model.__name__}: {exc}")
                continue
            out.append(Request(msg, self.key, q))
        return out
