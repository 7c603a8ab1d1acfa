"""The operator bridge's core, independent of how the headset talks to us.

Two jobs, with no sockets, no Zenoh and no clock of its own (callers pass ``now_ns``, a monotonic
time in integer nanoseconds, so the bounds below hold exactly on a test's fake clock):

1. Controller state out. A transport (the ROS-TCP server for the Quest apps, later a WebXR page)
   turns what an app sends into :class:`HandUpdate` s: partial values of one hand in the app's own
   frame. The core merges the latest values per client and hand, converts velocities (and the pose)
   to the robot frame with the client's :class:`AxisMap`, and returns the fields of a
   ``ControllerState`` to publish, but only for the client that owns the controls.

   Ownership (``ownership = "first"``): a client becomes the controller only after it has streamed
   valid input for ``claim_after_ms`` (a run of velocity/button samples with no gap over
   ``stream_gap_ms``; a NaN/inf sample restarts the run); registering a topic, keepalives or poses
   alone never give the controls. The controller keeps them while it is present (a valid sample
   within ``owner_timeout_ms``) and connected; another client takes over only when it is gone, or
   by an explicit :meth:`BridgeCore.takeover` (the operator's command). ``"all"``: every client
   that has streamed for ``claim_after_ms`` drives (experiments with two apps; not for a lab
   network).

2. Haptics in. The core keeps the latest feedback value and decides what each haptic sink (one
   topic of one client: a per-hand sink, or a sink that carries the hand in the message) must
   receive: the value on every new feedback, the same value again ``refresh_period_ms`` after the
   last refresh (the headset stops a vibration by itself 2 s after the last command), and amplitude
   0 as soon as the feedback is older than ``feedback_max_age_ms`` or the haptics service's last
   liveliness token is gone. A sink that stops being a target (other hand, other client) gets one
   zero, then nothing.
"""
from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass, field
from typing import Hashable, Iterable, Literal, Sequence

Hand = Literal["left", "right"]
HANDS: tuple[Hand, Hand] = ("left", "right")
Ownership = Literal["first", "all"]

#: The authors' Unity -> robot map: lin = (-x, -z, y), ang = (eul_y, -eul_z, -eul_x).
AUTHORS_LINEAR: tuple[str, str, str] = ("-x", "-z", "y")
AUTHORS_ANGULAR: tuple[str, str, str] = ("y", "-z", "-x")

_AXIS = re.compile(r"^([+-]?)([xyz])$")


def ms_to_ns(ms: float) -> int:
    """Milliseconds (a config value) -> integer nanoseconds."""
    return int(round(ms * 1e6))


class SampleError(ValueError):
    """An update with values that cannot be a controller state (NaN, infinity)."""


# --------------------------------------------------------------------------------------------
# Axis map
# --------------------------------------------------------------------------------------------


def parse_axes(spec: Sequence[str]) -> tuple[tuple[int | None, float], ...]:
    """``("-x", "-z", "y")`` -> ((index, sign), ...); ``"0"`` gives a zero component."""
    if len(spec) != 3:
        raise ValueError(f"an axis map needs 3 entries, got {list(spec)!r}")
    out = []
    for s in spec:
        s = str(s).strip()
        if s == "0":
            out.append((None, 0.0))
            continue
        m = _AXIS.match(s)
        if not m:
            raise ValueError(f"axis map entry {s!r} must be x, y, z with an optional sign, or 0")
        out.append(("xyz".index(m.group(2)), -1.0 if m.group(1) == "-" else 1.0))
    return tuple(out)


@dataclass(frozen=True)
class AxisMap:
    """Robot-frame component i = sign_i * app component index_i (for linear and angular separately).

    ``position`` goes through the linear map; the quaternion's vector part through the angular map
    (its scalar part is unchanged), which keeps it a unit quaternion.
    """

    linear: tuple[str, str, str] = AUTHORS_LINEAR
    angular: tuple[str, str, str] = AUTHORS_ANGULAR

    def __post_init__(self) -> None:
        object.__setattr__(self, "_lin", parse_axes(self.linear))
        object.__setattr__(self, "_ang", parse_axes(self.angular))

    @staticmethod
    def _apply(axes, v: Sequence[float]) -> tuple[float, float, float]:
        return tuple(0.0 if i is None else s * float(v[i]) + 0.0 for i, s in axes)  # +0.0: no -0.0

    def lin(self, v: Sequence[float]) -> tuple[float, float, float]:
        return self._apply(self._lin, v)

    def ang(self, v: Sequence[float]) -> tuple[float, float, float]:
        return self._apply(self._ang, v)

    def quat(self, q: Sequence[float]) -> tuple[float, float, float, float]:
        return (*self.ang(q[:3]), float(q[3]))


IDENTITY = AxisMap(("x", "y", "z"), ("x", "y", "z"))


# --------------------------------------------------------------------------------------------
# Controller state out
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandUpdate:
    """Part of one hand's controller, in the app's frame; None = not in this sample.

    ``publish``: whether this sample should produce a controller state (velocities and buttons do;
    a pose alone is only merged).
    """

    hand: Hand
    linear: tuple[float, float, float] | None = None
    angular: tuple[float, float, float] | None = None
    position: tuple[float, float, float] | None = None
    orientation: tuple[float, float, float, float] | None = None
    button_a: bool | None = None
    button_b: bool | None = None
    index_trigger: float | None = None
    grip_trigger: float | None = None
    thumbstick: tuple[float, float] | None = None
    publish: bool = True

    def check(self) -> None:
        for name in ("linear", "angular", "position", "orientation", "thumbstick"):
            v = getattr(self, name)
            if v is not None and not all(math.isfinite(float(x)) for x in v):
                raise SampleError(f"{self.hand} {name} is not finite: {v!r}")
        for name in ("index_trigger", "grip_trigger"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(float(v)):
                raise SampleError(f"{self.hand} {name} is not finite: {v!r}")
        if self.orientation is not None and sum(float(x) ** 2 for x in self.orientation) < 1e-6:
            raise SampleError(f"{self.hand} orientation is a zero quaternion")


def _clip(x: float, lo: float, hi: float) -> float:
    return min(hi, max(lo, float(x)))


@dataclass
class _HandState:
    linear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position: tuple[float, float, float] | None = None
    orientation: tuple[float, float, float, float] | None = None
    button_a: bool = False
    button_b: bool = False
    index_trigger: float = 0.0
    grip_trigger: float = 0.0
    thumbstick: tuple[float, float] = (0.0, 0.0)

    def merge(self, u: HandUpdate, amap: AxisMap) -> None:
        if u.linear is not None:
            self.linear = amap.lin(u.linear)
        if u.angular is not None:
            self.angular = amap.ang(u.angular)
        if u.position is not None:
            self.position = amap.lin(u.position)
        if u.orientation is not None:
            q = amap.quat(u.orientation)
            n = math.sqrt(sum(c * c for c in q))
            self.orientation = tuple(c / n for c in q)
        if u.button_a is not None:
            self.button_a = bool(u.button_a)
        if u.button_b is not None:
            self.button_b = bool(u.button_b)
        if u.index_trigger is not None:
            self.index_trigger = _clip(u.index_trigger, 0.0, 1.0)
        if u.grip_trigger is not None:
            self.grip_trigger = _clip(u.grip_trigger, 0.0, 1.0)
        if u.thumbstick is not None:
            self.thumbstick = (_clip(u.thumbstick[0], -1.0, 1.0), _clip(u.thumbstick[1], -1.0, 1.0))

    def fields(self, hand: Hand, app: str) -> dict:
        """Keyword arguments of a ``ControllerState`` (all but the header)."""
        return {"hand": hand, "linear_mps": self.linear, "angular_radps": self.angular, "button_a": self.button_a,
                "button_b": self.button_b, "index_trigger": self.index_trigger, "grip_trigger": self.grip_trigger,
                "thumbstick": self.thumbstick, "position_m": self.position, "orientation_xyzw": self.orientation,
                "app": app[:64]}


def _session_id(client: Hashable) -> int:
    """A non-negative int naming the connection (``ControllerState.session``)."""
    if isinstance(client, int) and client >= 0:
        return client
    return zlib.crc32(repr(client).encode())


# --------------------------------------------------------------------------------------------
# Haptics in
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HapticSink:
    """Where one client wants vibration commands. ``hand`` None: the message carries the hand."""

    key: Hashable  # e.g. the exact topic the app subscribed with
    hand: Hand | None
    kind: str  # how the transport encodes it (e.g. "quest2ros", "paper_app")


@dataclass(frozen=True)
class HapticSend:
    """One vibration command for the transport to deliver: (frequency, amplitude) both in [0, 1]."""

    client: Hashable
    sink: HapticSink
    amplitude: float
    frequency: float
    hand: Hand


@dataclass
class _Client:
    id: Hashable
    order: int
    label: str = ""
    app: str = ""
    registered: bool = False  # registered a controller topic (``__publish``): an app, not yet a controller
    connected_ns: int = 0
    stream_start_ns: int | None = None  # start of the current run of valid input (None: no run)
    last_valid_ns: int | None = None  # newest valid input sample
    valid_samples: int = 0
    hands: dict[str, _HandState] = field(default_factory=dict)
    sinks: dict[Hashable, HapticSink] = field(default_factory=dict)


class BridgeCore:
    """Clients, ownership, controller-state merging and the haptic schedule. Not thread-safe: one loop."""

    def __init__(self, *, axis_maps: dict[str, AxisMap] | None = None, default_axis_map: AxisMap | None = None,
                 ownership: Ownership = "first", haptic_hand: Literal["left", "right", "message"] = "right",
                 haptics_to: Literal["all", "owner"] = "all", refresh_period_ms: float = 400.0,
                 feedback_max_age_ms: float = 250.0, require_haptics_alive: bool = True,
                 claim_after_ms: float = 500.0, stream_gap_ms: float = 250.0, owner_timeout_ms: float = 1000.0):
        if ownership not in ("first", "all"):
            raise ValueError(f"ownership {ownership!r} must be first or all")
        if not (claim_after_ms >= 0 and stream_gap_ms > 0 and owner_timeout_ms > 0):
            raise ValueError("claim_after_ms must be >= 0, stream_gap_ms and owner_timeout_ms > 0")
        if haptic_hand not in ("left", "right", "message"):
            raise ValueError(f"haptic hand {haptic_hand!r} must be left, right or message")
        if haptics_to not in ("all", "owner"):
            raise ValueError(f"haptics_to {haptics_to!r} must be all or owner")
        if not (refresh_period_ms > 0 and feedback_max_age_ms > 0):
            raise ValueError("refresh period and feedback max age must be > 0")
        self.axis_maps = dict(axis_maps or {})
        self.default_axis_map = default_axis_map or AxisMap()
        self.ownership = ownership
        self.haptic_hand = haptic_hand
        self.haptics_to = haptics_to
        # Integer nanoseconds: the bounds hold exactly (no float rounding at 400 ms or 250 ms).
        self.refresh_period_ns = ms_to_ns(refresh_period_ms)
        self.feedback_max_age_ns = ms_to_ns(feedback_max_age_ms)
        self.require_haptics_alive = require_haptics_alive
        self.claim_after_ns = ms_to_ns(claim_after_ms)
        self.stream_gap_ns = ms_to_ns(stream_gap_ms)
        self.owner_timeout_ns = ms_to_ns(owner_timeout_ms)
        self._now_ns = 0  # the newest time a caller passed (for calls that have none)
        self._clients: dict[Hashable, _Client] = {}
        self._order = 0
        self._owners: tuple[Hashable, ...] = ()
        # haptics
        self._feedback: tuple[float, float, Hand] | None = None  # (amplitude, frequency, hand) as received
        self._feedback_ns: int | None = None  # when the newest feedback arrived
        self._alive: set[Hashable] = set()  # the haptics service's liveliness tokens present now
        self._target_hand: Hand = "right" if haptic_hand == "message" else haptic_hand
        self._last: dict[tuple[Hashable, Hashable], tuple[float, float, Hand]] = {}
        self._last_refresh_ns: int | None = None
        self.sends = 0

    # ---- clients and ownership --------------------------------------------------------------
    def _at(self, now_ns: int | None) -> int:
        """``now_ns`` (remembered), or the newest time seen when a caller has none."""
        if now_ns is None:
            return self._now_ns
        self._now_ns = max(self._now_ns, now_ns)
        return now_ns

    def add_client(self, client: Hashable, label: str = "", now_ns: int | None = None) -> None:
        self._order += 1
        self._clients[client] = _Client(client, self._order, label, connected_ns=self._at(now_ns))

    def remove_client(self, client: Hashable, now_ns: int | None = None) -> None:
        c = self._clients.pop(client, None)
        if c is None:
            return
        for key in c.sinks:
            self._last.pop((client, key), None)
        self._recompute_owners(self._at(now_ns))

    def set_controller(self, client: Hashable, app: str) -> None:
        """A client registered a controller topic of ``app``: it is an app, but not a controller
        until it streams (see the module docstring)."""
        c = self._clients.get(client)
        if c is None:
            return
        if app and not c.app:
            c.app = app
        c.registered = True

    def streaming(self, client: Hashable, now_ns: int) -> bool:
        """The client sent a valid input sample within ``stream_gap_ms``."""
        c = self._clients.get(client)
        return c is not None and c.last_valid_ns is not None and now_ns - c.last_valid_ns <= self.stream_gap_ns

    def _eligible(self, c: _Client, now_ns: int) -> bool:
        return (c.stream_start_ns is not None and self.streaming(c.id, now_ns)
                and now_ns - c.stream_start_ns >= self.claim_after_ns)

    def _present(self, c: _Client, now_ns: int) -> bool:
        return c.last_valid_ns is not None and now_ns - c.last_valid_ns <= self.owner_timeout_ns

    def _recompute_owners(self, now_ns: int) -> None:
        kept = [o for o in self._owners if o in self._clients and self._present(self._clients[o], now_ns)]
        eligible = sorted((c for c in self._clients.values() if self._eligible(c, now_ns)),
                          key=lambda c: (c.stream_start_ns, c.order))
        if self.ownership == "first":
            owners: tuple = (kept[0],) if kept else ((eligible[0].id,) if eligible else ())
        else:
            ids = set(kept) | {c.id for c in eligible}
            owners = tuple(sorted(ids, key=lambda i: self._clients[i].order))
        self._owners = owners

    def takeover(self, client: Hashable, now_ns: int) -> tuple[bool, str]:
        """The operator's explicit command: ``client`` takes the controls now, if it is streaming
        valid input (it need not have streamed for ``claim_after_ms``: the operator vouches for it)."""
        now_ns = self._at(now_ns)
        c = self._clients.get(client)
        if c is None:
            return False, f"no connection {client}"
        if self.ownership == "all":
            return False, "ownership is 'all': every streaming app drives already"
        if not self.streaming(client, now_ns):
            return False, f"connection {client} {self.label(client)} is not streaming valid input"
        before = self._owners
        if before == (client,):
            return True, f"connection {client} {self.label(client)} has the controls already"
        self._owners = (client,)
        was = f" from connection {before[0]}" if before else ""
        return True, f"connection {client} {self.label(client)} took the controls{was}"

    @property
    def owners(self) -> tuple[Hashable, ...]:
        return self._owners

    @property
    def clients(self) -> list[Hashable]:
        return list(self._clients)

    def label(self, client: Hashable) -> str:
        c = self._clients.get(client)
        return "" if c is None else f"{c.label} ({c.app or 'unknown app'})"

    def connections(self, now_ns: int) -> list[dict]:
        """What the operator's status shows per client (``BridgeConnection`` fields)."""
        out = []
        for c in self._clients.values():
            streamed = 0.0
            if c.stream_start_ns is not None and self.streaming(c.id, now_ns):
                streamed = (now_ns - c.stream_start_ns) / 1e6
            out.append({"connection": _session_id(c.id), "peer": c.label[:80], "app": c.app[:64],
                        "registered": c.registered, "streaming": self.streaming(c.id, now_ns),
                        "streamed_ms": round(streamed, 3), "owner": c.id in self._owners})
        return out

    def update(self, client: Hashable, app: str, updates: Iterable[HandUpdate], now_ns: int) -> list[dict]:
        """Merge a sample that arrived at ``now_ns``; return the ``ControllerState`` fields to publish
        (empty unless ``client`` owns the controls, which this sample may have just won).

        Raises :class:`SampleError` (nothing merged; the client's run of valid input restarts) if
        any value is not finite.
        """
        now_ns = self._at(now_ns)
        c = self._clients.get(client)
        if c is None:
            return []
        updates = list(updates)
        try:
            for u in updates:
                u.check()
        except SampleError:
            c.stream_start_ns = None
            raise
        if app and not c.app:
            c.app = app
        if any(u.publish for u in updates):
            if c.stream_start_ns is None or c.last_valid_ns is None or now_ns - c.last_valid_ns > self.stream_gap_ns:
                c.stream_start_ns = now_ns
            c.last_valid_ns = now_ns
            c.valid_samples += 1
        self._recompute_owners(now_ns)
        amap = self.axis_maps.get(app, self.default_axis_map)
        out = []
        for u in updates:
            st = c.hands.setdefault(u.hand, _HandState())
            st.merge(u, amap)
            if u.publish and client in self._owners:
                out.append(dict(st.fields(u.hand, c.app or app), session=_session_id(c.id)))
        return out

    # ---- haptics ----------------------------------------------------------------------------
    # Times are the caller's monotonic clock in integer ns; only differences matter.
    def add_sink(self, client: Hashable, sink: HapticSink, now_ns: int) -> list[HapticSend]:
        """Register a haptic sink; it gets the current value at once."""
        c = self._clients.get(client)
        if c is None:
            return []
        c.sinks[sink.key] = sink
        self._last.pop((client, sink.key), None)
        return self._round(now_ns, force=False)

    def remove_sink(self, client: Hashable, key: Hashable) -> None:
        c = self._clients.get(client)
        if c is not None and c.sinks.pop(key, None) is not None:
            self._last.pop((client, key), None)

    def set_feedback(self, amplitude: float, frequency: float, hand: Hand, received_ns: int,
                     now_ns: int) -> list[HapticSend]:
        """A new feedback value (arrived at ``received_ns``): sent to every target sink now."""
        if not (math.isfinite(amplitude) and math.isfinite(frequency)):
            raise SampleError("feedback amplitude/frequency not finite")
        self._feedback = (_clip(amplitude, 0.0, 1.0), _clip(frequency, 0.0, 1.0), hand)
        self._feedback_ns = received_ns
        if self.haptic_hand == "message" and hand in HANDS:
            self._target_hand = hand
        return self._round(now_ns, force=True)

    def set_haptics_alive(self, token: Hashable, present: bool, now_ns: int) -> list[HapticSend]:
        """A liveliness token of the haptics service appeared or vanished; a vanished service zeroes at once."""
        (self._alive.add if present else self._alive.discard)(token)
        return self._round(now_ns, force=False)

    @property
    def haptics_alive(self) -> bool:
        return bool(self._alive) or not self.require_haptics_alive

    def feedback_fresh(self, now_ns: int) -> bool:
        """The newest feedback is at most ``feedback_max_age_ms`` old (older counts as missing)."""
        return self._feedback_ns is not None and now_ns - self._feedback_ns <= self.feedback_max_age_ns

    def poll(self, now_ns: int) -> list[HapticSend]:
        """Call often: refresh when due, and zero at once when the feedback goes stale; an owner
        that has gone silent for ``owner_timeout_ms`` loses the controls here."""
        self._recompute_owners(self._at(now_ns))
        due = self._last_refresh_ns is None or now_ns - self._last_refresh_ns >= self.refresh_period_ns
        return self._round(now_ns, force=due)

    def next_due_ns(self, now_ns: int) -> int:
        """The next time :meth:`poll` has something to do: a refresh, fresh feedback going stale, an
        owner's silence reaching ``owner_timeout_ms``."""
        if self._last_refresh_ns is None:
            return now_ns
        due = self._last_refresh_ns + self.refresh_period_ns
        if self.feedback_fresh(now_ns):
            due = min(due, self._feedback_ns + self.feedback_max_age_ns + 1)
        for o in self._owners:
            c = self._clients.get(o)
            if c is not None and c.last_valid_ns is not None:
                due = min(due, c.last_valid_ns + self.owner_timeout_ns + 1)
        return max(now_ns, due)

    def stop_all(self) -> list[HapticSend]:
        """Zero for every sink that was last told to vibrate (on shutdown)."""
        out = []
        for c in self._clients.values():
            for sink in c.sinks.values():
                last = self._last.get((c.id, sink.key))
                if last is not None and last[0] > 0:
                    hand = last[2]
                    out.append(HapticSend(c.id, sink, 0.0, 0.0, hand))
                    self._last[(c.id, sink.key)] = (0.0, 0.0, hand)
        self.sends += len(out)
        return out

    def effective(self, now_ns: int) -> tuple[float, float]:
        """(amplitude, frequency) the operator should feel now; (0, 0) stops the vibration."""
        if self._feedback is None or not self.feedback_fresh(now_ns) or not self.haptics_alive \
                or self._feedback[0] <= 0.0:
            return 0.0, 0.0
        return self._feedback[0], self._feedback[1]

    def _targets(self, c: _Client) -> bool:
        return self.haptics_to == "all" or c.id in self._owners

    def _round(self, now_ns: int, force: bool) -> list[HapticSend]:
        amp, freq = self.effective(now_ns)
        target = self._target_hand
        out = []
        for c in self._clients.values():
            client_is_target = self._targets(c)
            for sink in c.sinks.values():
                hand = sink.hand or target
                eligible = client_is_target and hand == target
                want = (amp, freq, hand) if eligible else (0.0, 0.0, hand)
                last = self._last.get((c.id, sink.key))
                if sink.hand is None and last is not None and last[2] != hand and last[0] > 0:
                    # The message names the hand: stop the hand that was vibrating before moving on.
                    out.append(HapticSend(c.id, sink, 0.0, 0.0, last[2]))
                # A sink that is not a target gets one zero (also when it is new: explicit), then nothing.
                if (force and eligible) or want != last:
                    out.append(HapticSend(c.id, sink, want[0], want[1], hand))
                    self._last[(c.id, sink.key)] = want
        if force:
            self._last_refresh_ns = now_ns
        self.sends += len(out)
        return out
