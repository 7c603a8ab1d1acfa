"""The WebXR page as the bridge sees it: what a page may send, what it means, and the pulses it plays.

Pure (no sockets, no Zenoh, no clock of its own: times are integer monotonic ns passed in, the page's
own frame times are its milliseconds). The transport (:mod:`.webxr_server`) and the service wiring
use it; the decisions below have fake-clock tests in ``tests/test_webxr_logic.py``.

**What a page sends** (:func:`parse_message`): one JSON text message per XR frame,

    {"type": "frame", "seq": 12, "t": 1234.5,
     "hands": [{"hand": "right", "pos": [x, y, z], "quat": [x, y, z, w], "lin": [..] | null,
                "ang": [..] | null, "emu": false, "buttons": [[pressed, value], ...], "axes": [...]}]}

``t`` is the frame's time on the page [ms]; ``pos``/``quat`` the grip space's pose in the session's
``local`` reference space (null while the controller is not tracked); ``lin``/``ang`` XRPose's
``linearVelocity``/``angularVelocity`` [m/s, rad/s] where the browser gives them (null otherwise);
``emu`` XRPose's ``emulatedPosition``; ``buttons``/``axes`` the gamepad in the ``xr-standard``
mapping. Anything else (another type, a missing or non-finite number, a value out of its range, too
many entries, a message over its byte bound) is a :class:`PageError`: that message is dropped.

**What it means** (:class:`PageHands`): per hand, a :class:`~.logic.HandUpdate` in the WebXR frame
(the core's axis map for app ``webxr`` turns it into the robot frame):

- xr-standard: ``buttons[0]`` trigger -> ``index_trigger`` (value), ``buttons[1]`` squeeze ->
  ``grip_trigger`` (value), ``buttons[4]`` A/X -> ``button_a`` (pressed), ``buttons[5]`` B/Y ->
  ``button_b`` (pressed), ``axes[2], axes[3]`` thumbstick -> ``thumbstick`` = (x, -y): WebXR's stick
  y grows towards the user, the Quest apps' grows away from them. A missing entry is released.
- velocity: XRPose's where given, else finite differences of two poses at least ``MIN_DT_MS`` and
  at most ``max_gap_ms`` apart (page time: frames that come bunched together, or with the same
  time, keep the previous estimate and difference over the longer span next time), else zero. A
  controller that is not tracked, or whose position is only estimated (``emulatedPosition``),
  sends zero linear velocity: a lost controller never keeps the arm moving at its last speed.

**Vibration that ends by itself** (:class:`PulsePlanner`): the core says, per hand, what the operator
should feel (the same schedule as the ROS-TCP apps: every new feedback value, zero as soon as the
feedback is stale or the haptics service gone). A page does not get a level to hold: it gets pulses
of ``pulse_ms`` that end by themselves, renewed every ``pulse_renew_ms`` while the core's value is
above zero, and at once when the value changes. So a dead bridge, a stalled link or a closed page
leave the controller vibrating at most ``pulse_ms`` after the last pulse (200 ms by default: 2x the
100 ms renewal), instead of the Quest apps' 2 s auto-stop. Each goes out as
``{"type": "haptic", "seq": n, "t": ms, "hand": ..., "amplitude": a, "frequency": f, "duration_ms": d}``
(:meth:`Pulse.message`: ``seq`` counts this page's haptic messages from 1, ``t`` is the bridge's send
time; ``duration_ms`` 0 = stop now).

**Who may talk** (:func:`refusal`): the page is served under IP literals, ``localhost`` and the
configured host names only (DNS rebinding), and its WebSocket opens only from the page's own origin
(``https://<Host>``). Who may connect at all is :mod:`.access` (the same rules as the ROS-TCP port).
"""
from __future__ import annotations

import ipaddress
import json
import math
from dataclasses import dataclass, field

from .logic import HANDS, Hand, HandUpdate

WEBXR_APP = "webxr"

#: WebXR's ``local`` space is right-handed, x right, y up, -z ahead of the user; Unity's is left-handed
#: (z ahead). Unity = (x, y, -z) of WebXR, so the authors' Unity map (-x, -z, y) is (-x, z, y) here: the
#: same physical motion moves the robot the same way from either front end. It is a proper rotation, so
#: angular velocities (and the quaternion's vector part) take the same map.
WEBXR_LINEAR: tuple[str, str, str] = ("-x", "z", "y")
WEBXR_ANGULAR: tuple[str, str, str] = ("-x", "z", "y")

# xr-standard gamepad mapping (WebXR Gamepads Module)
BUTTON_TRIGGER, BUTTON_SQUEEZE, BUTTON_THUMBSTICK, BUTTON_A, BUTTON_B = 0, 1, 3, 4, 5
AXIS_STICK_X, AXIS_STICK_Y = 2, 3

MAX_BUTTONS = 16
MAX_AXES = 8
#: no pose coordinate [m] or velocity [m/s, rad/s] a controller can have is this large
MAX_ABS = 1.0e4
MS = 1_000_000  # ns
#: finite differences span at least this [ms]: a shorter one is all rounding noise (poses come in µm)
MIN_DT_MS = 4.0


class PageError(ValueError):
    """A message a page may not send (the text says why)."""


# --------------------------------------------------------------------------------------------
# Messages from the page
# --------------------------------------------------------------------------------------------

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class HandSample:
    """One controller in one XR frame, as the page saw it (WebXR frame)."""

    hand: Hand
    position: Vec3 | None = None
    orientation: Quat | None = None
    linear: Vec3 | None = None
    angular: Vec3 | None = None
    emulated: bool = False
    buttons: tuple[tuple[bool, float], ...] = ()
    axes: tuple[float, ...] = ()


@dataclass(frozen=True)
class PageFrame:
    seq: int
    t_ms: float
    hands: tuple[HandSample, ...]


def _reject_constant(name: str):
    raise PageError(f"{name} is not a number JSON allows")


def _num(v, what: str, lo: float = -MAX_ABS, hi: float = MAX_ABS) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PageError(f"{what} must be a number")
    x = float(v)
    if not (math.isfinite(x) and lo <= x <= hi):
        raise PageError(f"{what} = {v!r} is out of [{lo:g}, {hi:g}]")
    return x


def _vec(v, n: int, what: str) -> tuple[float, ...] | None:
    if v is None:
        return None
    if not isinstance(v, list) or len(v) != n:
        raise PageError(f"{what} must be a list of {n} numbers or null")
    return tuple(_num(x, what) for x in v)


def _hand(d, index: int) -> HandSample:
    if not isinstance(d, dict):
        raise PageError(f"hands[{index}] must be an object")
    hand = d.get("hand")
    if hand not in HANDS:
        raise PageError(f"hands[{index}].hand must be left or right")
    quat = _vec(d.get("quat"), 4, f"{hand} quat")
    if quat is not None and sum(c * c for c in quat) < 1e-6:
        raise PageError(f"{hand} quat is a zero quaternion")
    buttons_in = d.get("buttons", [])
    if not isinstance(buttons_in, list) or len(buttons_in) > MAX_BUTTONS:
        raise PageError(f"{hand} buttons must be a list of at most {MAX_BUTTONS}")
    buttons = []
    for i, b in enumerate(buttons_in):
        if not isinstance(b, list) or len(b) != 2 or b[0] not in (0, 1, True, False):
            raise PageError(f"{hand} buttons[{i}] must be [pressed 0|1, value]")
        buttons.append((bool(b[0]), _num(b[1], f"{hand} buttons[{i}] value", 0.0, 1.0)))
    axes_in = d.get("axes", [])
    if not isinstance(axes_in, list) or len(axes_in) > MAX_AXES:
        raise PageError(f"{hand} axes must be a list of at most {MAX_AXES}")
    emu = d.get("emu", False)
    if not isinstance(emu, bool):
        raise PageError(f"{hand} emu must be true or false")
    return HandSample(hand=hand, position=_vec(d.get("pos"), 3, f"{hand} pos"), orientation=quat,
                      linear=_vec(d.get("lin"), 3, f"{hand} lin"), angular=_vec(d.get("ang"), 3, f"{hand} ang"),
                      emulated=emu, buttons=tuple(buttons),
                      axes=tuple(_num(a, f"{hand} axes[{i}]", -1.0, 1.0) for i, a in enumerate(axes_in)))


def parse_message(data: str | bytes, max_bytes: int) -> PageFrame:
    """A page's message -> :class:`PageFrame`; :class:`PageError` if it is not one (see the module doc)."""
    if len(data) > max_bytes:  # str: characters >= bytes / 4; the transport bounds the bytes already
        raise PageError(f"message of {len(data)} bytes is over {max_bytes}")
    try:
        d = json.loads(data, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        if isinstance(exc, PageError):
            raise
        raise PageError(f"not JSON: {str(exc)[:80]}") from None
    if not isinstance(d, dict) or d.get("type") != "frame":
        raise PageError("a page sends {\"type\": \"frame\", ...} messages only")
    seq = d.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2 ** 53:
        raise PageError("seq must be a non-negative integer")
    t = _num(d.get("t"), "t", 0.0, 1.0e12)
    hands_in = d.get("hands")
    if not isinstance(hands_in, list) or len(hands_in) > len(HANDS):
        raise PageError("hands must be a list of at most 2")
    hands = tuple(_hand(h, i) for i, h in enumerate(hands_in))
    if len({h.hand for h in hands}) != len(hands):
        raise PageError("a hand appears twice")
    return PageFrame(seq=seq, t_ms=t, hands=hands)


# --------------------------------------------------------------------------------------------
# What it means: hand updates, velocity by finite differences when XRPose has none
# --------------------------------------------------------------------------------------------


def _qmul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def _normalised(q: Quat) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def angular_velocity(q0: Quat, q1: Quat, dt_s: float) -> Vec3:
    """The constant angular velocity [rad/s] (in the reference space) that turns ``q0`` into ``q1``
    in ``dt_s``: the rotation ``q1 * q0^-1`` as axis x angle / dt (the shorter way round)."""
    a, b = _normalised(q0), _normalised(q1)
    rx, ry, rz, rw = _qmul(b, (-a[0], -a[1], -a[2], a[3]))
    if rw < 0:  # q and -q are the same rotation: take the one under half a turn
        rx, ry, rz, rw = -rx, -ry, -rz, -rw
    s = math.sqrt(rx * rx + ry * ry + rz * rz)
    if s < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(s, rw)
    k = angle / (s * dt_s)
    return (rx * k, ry * k, rz * k)


@dataclass
class _Track:
    """The pose finite differences start from, and the newest estimate."""

    t_ms: float | None = None
    position: Vec3 | None = None
    orientation: Quat | None = None
    linear: Vec3 = (0.0, 0.0, 0.0)
    angular: Vec3 = (0.0, 0.0, 0.0)


def _pressed(buttons: tuple[tuple[bool, float], ...], i: int) -> bool:
    return i < len(buttons) and buttons[i][0]


def _value(buttons: tuple[tuple[bool, float], ...], i: int) -> float:
    return buttons[i][1] if i < len(buttons) else 0.0


@dataclass
class PageHands:
    """One page's controllers: :class:`PageFrame` -> the core's hand updates (WebXR frame)."""

    max_gap_ms: float = 100.0
    _tracks: dict[str, _Track] = field(default_factory=dict)
    #: how many hand samples took their velocity from XRPose / from finite differences / were zeroed
    from_pose: int = 0
    from_differences: int = 0
    zeroed: int = 0

    def updates(self, frame: PageFrame) -> list[HandUpdate]:
        out = []
        for h in frame.hands:
            tr = self._tracks.setdefault(h.hand, _Track())
            lin, ang = self._velocity(h, frame.t_ms, tr)
            b, axes = h.buttons, h.axes
            stick = (axes[AXIS_STICK_X] if len(axes) > AXIS_STICK_X else 0.0,
                     -axes[AXIS_STICK_Y] + 0.0 if len(axes) > AXIS_STICK_Y else 0.0)
            out.append(HandUpdate(h.hand, linear=lin, angular=ang, position=h.position, orientation=h.orientation,
                                  button_a=_pressed(b, BUTTON_A), button_b=_pressed(b, BUTTON_B),
                                  index_trigger=_value(b, BUTTON_TRIGGER), grip_trigger=_value(b, BUTTON_SQUEEZE),
                                  thumbstick=stick))
        return out

    def _velocity(self, h: HandSample, t_ms: float, tr: _Track) -> tuple[Vec3, Vec3]:
        zero = (0.0, 0.0, 0.0)
        if h.position is None or h.orientation is None:  # not tracked: nothing moves
            self.zeroed += 1
            self._tracks[h.hand] = _Track()
            return zero, zero
        dt_ms = None if tr.t_ms is None else t_ms - tr.t_ms
        if h.linear is not None and h.angular is not None:
            self.from_pose += 1
            self._tracks[h.hand] = _Track(t_ms, h.position, h.orientation)
            return (zero if h.emulated else h.linear), h.angular
        if dt_ms is not None and 0.0 <= dt_ms < MIN_DT_MS:
            # bunched frames: the span is too short to tell; keep the estimate and the older reference
            lin, ang = tr.linear, tr.angular
            self.from_differences += 1
        elif dt_ms is not None and MIN_DT_MS <= dt_ms <= self.max_gap_ms:
            lin = tuple((p - q) / (dt_ms / 1e3) for p, q in zip(h.position, tr.position))
            ang = angular_velocity(tr.orientation, h.orientation, dt_ms / 1e3)
            self._tracks[h.hand] = _Track(t_ms, h.position, h.orientation, lin, ang)
            self.from_differences += 1
        else:  # the first pose, a gap over max_gap_ms, or time going backwards: nothing to differ from
            lin = ang = zero
            self._tracks[h.hand] = _Track(t_ms, h.position, h.orientation)
            self.zeroed += 1
        if h.linear is not None:
            lin = h.linear
        if h.angular is not None:
            ang = h.angular
        return (zero if h.emulated else lin), ang


# --------------------------------------------------------------------------------------------
# Vibration: short pulses renewed while the core says vibrate
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pulse:
    """One command to the page: play ``amplitude`` [0, 1] on ``hand`` for ``duration_ms`` (0: stop now)."""

    hand: Hand
    amplitude: float
    frequency: float
    duration_ms: float
    renewal: bool = False  # the same value again (not a change)

    def message(self, seq: int, stamp_ns: int) -> dict:
        """The page's ``haptic`` message; ``t`` = when the bridge sent it [ms since the epoch, the bridge's
        clock: the stamp of its Zenoh messages], so a page's log tells the bridge's schedule from its own
        delivery delays."""
        return {"type": "haptic", "seq": seq, "t": round(stamp_ns / MS, 3), "hand": self.hand,
                "amplitude": round(self.amplitude, 6), "frequency": round(self.frequency, 6),
                "duration_ms": self.duration_ms}


@dataclass
class _HandPulse:
    amplitude: float = 0.0
    frequency: float = 0.0
    last_ns: int | None = None  # when the newest pulse (amplitude > 0) went out
    stopped: bool = True  # the page was told to stop (or never vibrated)


class PulsePlanner:
    """One page's pulses. Feed it the core's decisions (:meth:`command`); call :meth:`poll` when
    :meth:`next_due_ns` says so. Every pulse ends by itself ``pulse_ms`` after it was sent."""

    def __init__(self, renew_ms: float, pulse_ms: float):
        if not (0 < renew_ms <= pulse_ms):
            raise ValueError("need 0 < renew_ms <= pulse_ms")
        self.renew_ns = round(renew_ms * MS)
        self.pulse_ms = float(pulse_ms)
        self._hands: dict[str, _HandPulse] = {}
        self.pulses = 0
        self.renewals = 0
        self.stops = 0

    def command(self, hand: Hand, amplitude: float, frequency: float, now_ns: int) -> list[Pulse]:
        """What the operator should feel on ``hand`` from now on (from the core's schedule)."""
        st = self._hands.setdefault(hand, _HandPulse())
        amplitude = min(1.0, max(0.0, float(amplitude)))
        changed = (amplitude, frequency) != (st.amplitude, st.frequency)
        st.amplitude, st.frequency = amplitude, frequency
        if amplitude <= 0.0:
            st.last_ns = None
            if st.stopped:
                return []
            st.stopped = True
            self.stops += 1
            return [Pulse(hand, 0.0, 0.0, 0.0)]
        if changed or st.stopped or st.last_ns is None or now_ns - st.last_ns >= self.renew_ns:
            return [self._send(st, hand, now_ns, renewal=not changed and not st.stopped)]
        return []  # the page plays this value already; renewed at last_ns + renew

    def _send(self, st: _HandPulse, hand: Hand, now_ns: int, renewal: bool) -> Pulse:
        st.last_ns, st.stopped = now_ns, False
        self.pulses += 1
        self.renewals += renewal
        return Pulse(hand, st.amplitude, st.frequency, self.pulse_ms, renewal)

    def poll(self, now_ns: int) -> list[Pulse]:
        """The renewals that are due."""
        return [self._send(st, hand, now_ns, True) for hand, st in self._hands.items()
                if st.amplitude > 0.0 and st.last_ns is not None and now_ns - st.last_ns >= self.renew_ns]

    def next_due_ns(self) -> int | None:
        due = [st.last_ns + self.renew_ns for st in self._hands.values() if st.amplitude > 0.0 and st.last_ns is not None]
        return min(due) if due else None

    def stop_all(self) -> list[Pulse]:
        """A stop for every hand that may be vibrating (the bridge stops, the page goes)."""
        return [p for hand in list(self._hands) for p in self.command(hand, 0.0, 0.0, 0)]


# --------------------------------------------------------------------------------------------
# What the page is told about the controls
# --------------------------------------------------------------------------------------------


def control_state(conn, owners: tuple, streaming: bool) -> str:
    """``drives`` (this page has the controls), ``other`` (another app or page has them), ``claiming``
    (it streams; it drives once it has for claim_after_ms), ``idle`` (it sends no valid input)."""
    if conn in owners:
        return "drives"
    if owners:
        return "other"
    return "claiming" if streaming else "idle"


# --------------------------------------------------------------------------------------------
# Who may talk to the page's server (beyond the address rules of .access)
# --------------------------------------------------------------------------------------------


def split_host(host_header: str) -> tuple[str, str] | None:
    """``(name, port)`` of a Host header (lower case, IPv6 without brackets), None if malformed."""
    h = host_header.strip().lower()
    if not h or len(h) > 260 or any(c in h for c in "/@ \t\\"):
        return None
    if h.startswith("["):
        end = h.find("]")
        if end < 0:
            return None
        name, rest = h[1:end], h[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port = rest[1:]
    else:
        name, _, port = h.partition(":")
    if port and not port.isdigit():
        return None
    return (name, port) if name else None


def host_allowed(host_header: str | None, allowed_hosts: list[str] | tuple[str, ...]) -> bool:
    """IP literals, ``localhost`` and ``allowed_hosts``: a DNS name of someone else's pointing here is refused."""
    hp = split_host(host_header or "")
    if hp is None:
        return False
    name = hp[0]
    if name == "localhost" or name in allowed_hosts:
        return True
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


def origin_allowed(origin: str | None, host_header: str | None) -> bool:
    """The WebSocket opens only from the page's own origin, ``https://<Host>`` (no Origin: refused;
    every browser sends one)."""
    if not origin or not host_header:
        return False
    return origin.strip().lower() == "https://" + host_header.strip().lower()


def refusal(host_header: str | None, origin: str | None, websocket: bool,
            allowed_hosts: list[str] | tuple[str, ...]) -> str | None:
    """Why a request is refused (None: allowed)."""
    if not host_allowed(host_header, allowed_hosts):
        return (f"host {str(host_header)[:80]!r} is not one the page is served under "
                "(open it by the machine's IP address, or add the name to quest_bridge.webxr.allowed_hosts)")
    if websocket and not origin_allowed(origin, host_header):
        return f"origin {str(origin)[:80]!r} may not open the controller's WebSocket (only the page's own)"
    return None


class TokenBucket:
    """``rate_per_s`` sustained, ``burst`` at once; times in monotonic ns."""

    def __init__(self, rate_per_s: float, burst: int, now_ns: int):
        self.rate = float(rate_per_s)
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t_ns = now_ns

    def take(self, now_ns: int) -> bool:
        self.tokens = min(self.burst, self.tokens + max(0, now_ns - self.t_ns) / 1e9 * self.rate)
        self.t_ns = max(self.t_ns, now_ns)
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False
