"""Who may connect to the headset port, and which connection gives up its slot (pure, no sockets).

The Quest apps speak plain TCP with no credentials, so the bridge decides by the peer's address:

- **Allowed** without asking: loopback (``allow_loopback``, so ``t2h up --sim`` and the tests on
  this machine work as they are) and the addresses and networks of ``allow``
  (``["192.168.1.37", "10.0.0.0/24"]``).
- **Paired**: an address the operator confirmed on the robot side (``t2h quest-bridge pair
  ADDRESS``, or the console through the admin key). An unknown address that connects is refused
  and listed as a pending pairing request (``pairing = true``), so the operator sees which
  headset asks; the app retries by itself every second and gets in once its address is paired.
  Pairings are kept in a file (``pairing_store``) across restarts.

An address is not a secret: anyone on the same network who takes the headset's address gets its
rights. Keep the headset on a network you control (docs/quest.md).

Slots (:func:`pick_eviction`): at ``max_connections`` a newcomer is admitted by closing the
connection that looks least like a working app: never one that streams (a data frame on a topic it
registered, within ``streaming_window``) or that owns the controls; first one that never registered
a topic (keepalives only), then the one silent the longest. So sockets that only send keepalives
cannot lock the app out.

Times are integer monotonic ns passed in by the caller. :class:`AccessPolicy` is shared between
the socket thread (``check``) and the service loop (``pair``), so it takes a lock.
"""
from __future__ import annotations

import ipaddress
import threading
from dataclasses import dataclass
from typing import Iterable

IpNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network
IpAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

#: Pending pairing requests kept at most (the oldest is forgotten first) and for how long [ns].
MAX_PENDING = 16
PENDING_TTL_NS = 300 * 1_000_000_000
MAX_PAIRED = 64


def parse_address(text: str) -> IpAddress:
    """An IP address; an IPv4-mapped IPv6 address (``::ffff:10.0.0.5``) is its IPv4 one."""
    addr = ipaddress.ip_address(text.strip().strip("[]"))
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        return addr.ipv4_mapped
    return addr


def parse_network(text: str) -> IpNetwork:
    """``"10.0.0.5"`` (one address) or ``"10.0.0.0/24"``; ValueError with the entry if neither."""
    try:
        return ipaddress.ip_network(text.strip(), strict=False)
    except ValueError:
        raise ValueError(f"{text!r} is not an IP address or network (e.g. 192.168.1.37 or 10.0.0.0/24)") from None


@dataclass(frozen=True)
class Pending:
    """An unknown address that tried to connect."""

    address: str
    first_ns: int
    last_ns: int
    attempts: int


class AccessPolicy:
    """Allow-list, pairings and pending pairing requests (thread-safe)."""

    def __init__(self, allow_loopback: bool = True, allow: Iterable[str] = (), pairing: bool = True,
                 paired: Iterable[str] = ()):
        self.allow_loopback = allow_loopback
        self.allow: tuple[IpNetwork, ...] = tuple(parse_network(a) for a in allow)
        self.pairing = pairing
        self._paired: dict[str, IpAddress] = {}
        for p in paired:
            try:
                a = parse_address(p)
            except ValueError:
                continue  # a damaged store entry is dropped, not fatal
            self._paired[str(a)] = a
        self._pending: dict[str, Pending] = {}
        self._lock = threading.Lock()
        self.refused = 0

    # ---- decisions (socket thread) --------------------------------------------------------
    def allowed_without_pairing(self, addr: IpAddress) -> bool:
        return (self.allow_loopback and addr.is_loopback) or any(addr in n for n in self.allow)

    def check(self, host: str, now_ns: int) -> str | None:
        """None if ``host`` may connect, else why not (an unknown address becomes a pending request)."""
        try:
            addr = parse_address(host)
        except ValueError:
            return f"{host!r} is not an IP address"
        with self._lock:
            if self.allowed_without_pairing(addr) or str(addr) in self._paired:
                return None
            self.refused += 1
            if not self.pairing:
                return f"{addr} is not in quest_bridge.allow"
            self._expire(now_ns)
            key = str(addr)
            p = self._pending.get(key)
            if p is None and len(self._pending) >= MAX_PENDING:
                oldest = min(self._pending.values(), key=lambda q: q.last_ns)
                del self._pending[oldest.address]
            self._pending[key] = Pending(key, p.first_ns if p else now_ns, now_ns, (p.attempts if p else 0) + 1)
            return f"{addr} is not paired: confirm it on the robot side with `t2h quest-bridge pair {addr}`"

    # ---- the operator's side (service loop) ---------------------------------------------
    def pair(self, address: str, now_ns: int) -> tuple[bool, str]:
        """Confirm an address (pending or not: the operator may pair a headset before it asks)."""
        try:
            addr = parse_address(address)
        except ValueError:
            return False, f"{address!r} is not an IP address"
        key = str(addr)
        with self._lock:
            if key in self._paired:
                return True, f"{key} was already paired"
            if len(self._paired) >= MAX_PAIRED:
                return False, f"already {MAX_PAIRED} paired addresses: unpair one first"
            self._paired[key] = addr
            was_pending = self._pending.pop(key, None) is not None
        return True, f"paired {key}" + (" (it had asked)" if was_pending else " (it had not asked yet)")

    def unpair(self, address: str) -> tuple[bool, str]:
        try:
            key = str(parse_address(address))
        except ValueError:
            return False, f"{address!r} is not an IP address"
        with self._lock:
            if self._paired.pop(key, None) is None:
                return False, f"{key} was not paired"
        return True, f"unpaired {key} (its open connections are closed)"

    def is_allowed(self, host: str) -> bool:
        """Allowed now (for closing the open connections of an address that was unpaired)."""
        try:
            addr = parse_address(host)
        except ValueError:
            return False
        with self._lock:
            return self.allowed_without_pairing(addr) or str(addr) in self._paired

    def paired(self) -> list[str]:
        with self._lock:
            return sorted(self._paired)

    def pending(self, now_ns: int) -> list[Pending]:
        with self._lock:
            self._expire(now_ns)
            return sorted(self._pending.values(), key=lambda p: p.first_ns)

    def _expire(self, now_ns: int) -> None:
        for k in [k for k, p in self._pending.items() if now_ns - p.last_ns > PENDING_TTL_NS]:
            del self._pending[k]


def host_of(peer: str) -> str:
    """``"10.0.0.5:51234"`` / ``"[::1]:51234"`` -> the address part."""
    if peer.startswith("["):
        return peer[1:peer.index("]")]
    return peer.rsplit(":", 1)[0]


# --------------------------------------------------------------------------------------------
# Slots
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SlotView:
    """What the slot rule knows of one open connection (times: monotonic ns)."""

    conn: int
    connected_ns: int
    registered: bool  # it registered a topic it publishes (``__publish``)
    last_data_ns: int | None  # its newest data frame on such a topic
    protected: bool = False  # it owns the controls


def streaming(s: SlotView, now_ns: int, window_ns: int) -> bool:
    return s.last_data_ns is not None and now_ns - s.last_data_ns <= window_ns


def pick_eviction(slots: Iterable[SlotView], now_ns: int, window_ns: int) -> int | None:
    """The connection to close so that a newcomer gets a slot, or None (every slot is an app that
    streams, or owns the controls: the newcomer is refused)."""
    candidates = [s for s in slots if not s.protected and not streaming(s, now_ns, window_ns)]
    if not candidates:
        return None
    # unregistered first, then the longest silent (its last data, else its connection time)
    best = min(candidates, key=lambda s: (s.registered, s.last_data_ns if s.last_data_ns is not None
                                          else s.connected_ns, s.conn))
    return best.conn
