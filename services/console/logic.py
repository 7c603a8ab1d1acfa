"""The operator console's pure core: what the page shows, the JSON pushed to it, and the rules for its input.

No Zenoh and no web server here: :mod:`.service` hands every decoded message to a
:class:`ConsoleState` with its arrival time (integer monotonic ns, :meth:`Clock.monotonic_ns`),
and asks it for :meth:`ConsoleState.snapshot` at the page's rate. The page's commands are parsed
and bounded here (:func:`parse_command`, :class:`TokenBucket`, :class:`ResetGuard`), and so is
the decision whether a request may reach the server at all (:func:`refusal`: Host and Origin).

Plot times are ages: seconds before ``now`` (negative), so the page needs no clock of its own.
"""
from __future__ import annotations

import base64
import collections
import json
import math
import secrets
from dataclasses import dataclass

import cv2
import numpy as np

from t2h.schemas.messages import (
    AutonomyState,
    CalibrationStatus,
    HapticFeedback,
    Health,
    RobotState,
    SensorContact,
    SlipEvent,
    TactileFrame,
    VariationImage,
)
from t2h.services.runtime.images import frame_to_array

from .config import ConsoleConfig, is_loopback

NS = 1_000_000_000
#: services shown at most (a flood of made-up liveliness tokens must not grow the page without end)
MAX_SERVICES = 64
MAX_FLAGS = 8
MAX_LATENCIES = 16
MAX_TEXT = 200


def _age_ms(now_ns: int, t_ns: int) -> float:
    return round(max(0, now_ns - t_ns) / 1e6, 1)


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd) if math.isfinite(x) else 0.0


# ---- plot series ---------------------------------------------------------------------------------
class Series:
    """A time series over the last ``window_ns``, one value per ``bucket_ns`` (the bucket's maximum, so a
    short peak of f is never averaged away). Bounded: at most window / bucket + 1 buckets."""

    def __init__(self, window_ns: int, bucket_ns: int):
        self.window_ns = window_ns
        self.bucket_ns = bucket_ns
        self._b: collections.deque[list] = collections.deque(maxlen=window_ns // bucket_ns + 2)

    def add(self, t_ns: int, value: float) -> None:
        b = t_ns // self.bucket_ns
        if self._b and self._b[-1][0] == b:
            self._b[-1][1] = max(self._b[-1][1], value)
        elif not self._b or b > self._b[-1][0]:
            self._b.append([b, value])
        # a sample older than the newest bucket (reordered arrival) is dropped: it was already plotted past

    def points(self, now_ns: int) -> list[list[float]]:
        """``[[age_s (<= 0), value], ...]`` oldest first, within the window."""
        start = now_ns - self.window_ns
        while self._b and (self._b[0][0] + 1) * self.bucket_ns < start:
            self._b.popleft()
        return [[round(((b * self.bucket_ns) - now_ns) / NS, 3), _r(v)] for b, v in self._b]


# ---- services: liveliness and health -------------------------------------------------------------
def parse_alive_key(prefix: str, key: str) -> tuple[str, str] | None:
    """``(service, instance)`` of a liveliness key ``<prefix><service>/<instance>``, else None."""
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix):].split("/")
    return (parts[0], parts[1]) if len(parts) == 2 and all(parts) else None


@dataclass
class ServiceEntry:
    alive: bool = False
    seen_alive: bool = False
    changed_ns: int = 0
    health: Health | None = None
    health_ns: int = 0


class ServiceTable:
    """Which services are alive (their liveliness tokens) and what their health says."""

    def __init__(self, silent_ns: int):
        self.silent_ns = silent_ns
        self.entries: dict[tuple[str, str], ServiceEntry] = {}

    def _entry(self, sid: tuple[str, str]) -> ServiceEntry | None:
        if sid not in self.entries and len(self.entries) >= MAX_SERVICES:
            return None
        return self.entries.setdefault(sid, ServiceEntry())

    def token(self, sid: tuple[str, str], alive: bool, now_ns: int) -> None:
        e = self._entry(sid)
        if e is None:
            return
        if e.alive != alive:
            e.changed_ns = now_ns
        e.alive = alive
        e.seen_alive = e.seen_alive or alive

    def health(self, msg: Health, now_ns: int) -> None:
        e = self._entry((msg.service, msg.instance))
        if e is not None:
            e.health, e.health_ns = msg, now_ns

    def status(self, e: ServiceEntry, now_ns: int) -> str:
        """``alive``, ``silent`` (token, but no health for ``silent_ns``), ``dead`` (no token)."""
        if not e.alive:
            return "dead"
        if e.health is None or now_ns - e.health_ns > self.silent_ns:
            return "silent" if now_ns - max(e.changed_ns, e.health_ns) > self.silent_ns else "alive"
        return "alive"

    def is_alive(self, service: str) -> bool:
        return any(e.alive for (s, _), e in self.entries.items() if s == service)

    def rows(self, now_ns: int) -> list[dict]:
        out = []
        for (service, instance), e in sorted(self.entries.items()):
            h = e.health
            out.append({
                "service": service, "instance": instance, "status": self.status(e, now_ns),
                "since_s": round((now_ns - e.changed_ns) / NS, 1),
                "health": h.state if h else None,
                "health_age_s": round((now_ns - e.health_ns) / NS, 1) if h else None,
                "uptime_s": round(h.uptime_s, 1) if h else None,
                "flags": [f[:60] for f in h.flags[:MAX_FLAGS]] if h else [],
                "latency_ms": {k[:60]: _r(v, 3) for k, v in sorted(h.latency_ms.items())[:MAX_LATENCIES]} if h else {},
            })
        return out


# ---- the aggregate the page shows ----------------------------------------------------------------
@dataclass
class _Latest:
    msg: object = None
    t_ns: int = 0


class ConsoleState:
    """Everything the page shows, fed message by message with arrival times (monotonic ns)."""

    def __init__(self, cfg: ConsoleConfig, alive_prefix: str):
        self.cfg = cfg
        self.alive_prefix = alive_prefix
        window, bucket = int(cfg.plot_window_s * NS), int(cfg.plot_bucket_ms * 1e6)
        self.f = Series(window, bucket)
        self.p = {s: Series(window, bucket) for s in cfg.sensors}
        self.slips: collections.deque[tuple[int, str, int]] = collections.deque(maxlen=64)
        self.window_ns = window
        self.services = ServiceTable(int(cfg.health_silent_s * NS))
        self.robot = _Latest()
        self.autonomy = _Latest()
        self.calibration = _Latest()
        self.feedback = _Latest()
        self.contact = {s: _Latest() for s in cfg.sensors}
        self.max_age_ns = int(cfg.state_max_age_ms * 1e6)

    # -- inputs --
    def on_feedback(self, msg: HapticFeedback, t_ns: int) -> None:
        self.feedback = _Latest(msg, t_ns)
        self.f.add(t_ns, msg.amplitude)

    def on_contact(self, msg: SensorContact, t_ns: int) -> None:
        if msg.sensor_id in self.p:
            self.contact[msg.sensor_id] = _Latest(msg, t_ns)
            self.p[msg.sensor_id].add(t_ns, msg.p)

    def on_slip(self, msg: SlipEvent, t_ns: int) -> None:
        self.slips.append((t_ns, msg.sensor_id, msg.slip_count))

    def on_robot(self, msg: RobotState, t_ns: int) -> None:
        self.robot = _Latest(msg, t_ns)

    def on_autonomy(self, msg: AutonomyState, t_ns: int) -> None:
        self.autonomy = _Latest(msg, t_ns)

    def on_calibration(self, msg: CalibrationStatus, t_ns: int) -> None:
        self.calibration = _Latest(msg, t_ns)

    def on_health(self, msg: Health, t_ns: int) -> None:
        self.services.health(msg, t_ns)

    def on_token(self, key: str, alive: bool, t_ns: int) -> None:
        sid = parse_alive_key(self.alive_prefix, key)
        if sid is not None:
            self.services.token(sid, alive, t_ns)

    # -- output --
    def _aged(self, latest: _Latest, now_ns: int, body: dict) -> dict:
        body["age_ms"] = _age_ms(now_ns, latest.t_ns)
        body["stale"] = now_ns - latest.t_ns > self.max_age_ns
        return body

    def snapshot(self, now_ns: int) -> dict:
        """The ``state`` message the page renders (JSON-ready, bounded in size)."""
        out: dict = {"type": "state", "robot": None, "autonomy": None, "calibration": None, "feedback": None}
        if (rs := self.robot.msg) is not None:
            out["robot"] = self._aged(self.robot, now_ns, {
                "mode": rs.mode, "estop": rs.estop, "backend": rs.backend,
                "gripper_width_mm": _r(rs.gripper_width_m * 1000, 2),
                "ee_speed_mps": _r(math.sqrt(sum(v * v for v in rs.linear_mps)), 4),
                "grasped": rs.grasped, "grasp_id": rs.grasp_id, "message": rs.message[:MAX_TEXT],
                "autonomy_allowed": rs.autonomy_allowed})
        if (au := self.autonomy.msg) is not None:
            out["autonomy"] = self._aged(self.autonomy, now_ns, {
                "enabled": au.enabled, "state": au.state, "slip_count": au.slip_count, "zeta": _r(au.zeta),
                "grasp_id": au.grasp_id, "message": au.message[:MAX_TEXT]})
        if (cs := self.calibration.msg) is not None:
            out["calibration"] = {
                "state": cs.state, "progress": _r(cs.progress, 3), "calibration_id": cs.calibration_id,
                "message": cs.message[:MAX_TEXT], "age_ms": _age_ms(now_ns, self.calibration.t_ns),
                "sensors": {sid: {"state": sc.state, "eta": None if sc.eta is None else _r(sc.eta, 5),
                                  "frames": sc.frames} for sid, sc in sorted(cs.sensors.items())[:8]}}
        if (fb := self.feedback.msg) is not None:
            out["feedback"] = self._aged(self.feedback, now_ns, {
                "f": _r(fb.amplitude), "state": fb.state, "pattern": fb.pattern,
                "stale_sensors": list(fb.stale_sensors[:8])})
        out["contact"] = {s: (None if (c := lt.msg) is None else self._aged(lt, now_ns, {
            "p": _r(c.p, 5), "calibrated": c.calibrated, "eta": None if c.eta is None else _r(c.eta, 5),
            "stale": c.stale})) for s, lt in self.contact.items()}
        out["commander_alive"] = self.services.is_alive("commander")
        out["services"] = self.services.rows(now_ns)
        start = now_ns - self.window_ns
        out["plot"] = {
            "window_s": self.cfg.plot_window_s,
            "f": self.f.points(now_ns),
            "p": {s: series.points(now_ns) for s, series in self.p.items()},
            "slips": [[round((t - now_ns) / NS, 3), sid, n] for t, sid, n in self.slips if t >= start],
        }
        return out


# ---- images ---------------------------------------------------------------------------------------
def frame_jpeg(msg: TactileFrame, quality: int) -> bytes:
    """The frame as JPEG bytes for the page (a JPEG frame is passed on as it is). Raises DecodeError."""
    if msg.encoding == "jpeg":
        return msg.data
    img = frame_to_array(msg)
    if msg.pixel_format == "rgb8":
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def variation_png(msg: VariationImage) -> bytes:
    """Algorithm 1's binary image as PNG (lossless; a 0/255 image compresses to little)."""
    img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def image_message(sensor: str, kind: str, data: bytes | None, mime: str, age_ms: float | None,
                  p: float | None = None, note: str = "") -> dict:
    """One image slot of the page: ``data`` None means "not available" (``note`` says why)."""
    return {"type": "image", "sensor": sensor, "kind": kind, "mime": mime,
            "data": None if data is None else base64.b64encode(data).decode("ascii"),
            "age_ms": age_ms, "p": None if p is None else _r(p, 5), "note": note[:MAX_TEXT]}


# ---- the page's commands ---------------------------------------------------------------------------
OPS = ("calibrate", "autonomy", "estop", "estop_reset_arm", "estop_reset")
_FIELDS = {"calibrate": set(), "autonomy": {"enable"}, "estop": set(), "estop_reset_arm": set(),
           "estop_reset": {"token"}}


class CommandError(ValueError):
    """A message from the page that is not a valid command (too large, not JSON, unknown op, bad field)."""


@dataclass(frozen=True)
class Command:
    op: str
    enable: bool | None = None
    token: str | None = None


def parse_command(raw: str | bytes, max_bytes: int) -> Command:
    """Parse one page message ``{"op": ..., ...}``; raises :class:`CommandError` for anything else."""
    size = len(raw.encode() if isinstance(raw, str) else raw)
    if size > max_bytes:
        raise CommandError(f"message of {size} bytes (max {max_bytes})")
    try:
        obj = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise CommandError(f"not JSON: {str(exc)[:80]}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("op"), str):
        raise CommandError('expected an object {"op": ...}')
    op = obj["op"]
    if op not in OPS:
        raise CommandError(f"unknown op {op[:40]!r}")
    extra = set(obj) - {"op"} - _FIELDS[op]
    if extra:
        raise CommandError(f"{op}: unexpected fields {sorted(extra)[:5]}")
    if op == "autonomy":
        if not isinstance(obj.get("enable"), bool):
            raise CommandError('autonomy: needs "enable": true|false')
        return Command(op, enable=obj["enable"])
    if op == "estop_reset":
        tok = obj.get("token")
        if not isinstance(tok, str) or not 1 <= len(tok) <= 64:
            raise CommandError('estop_reset: needs the "token" of estop_reset_arm')
        return Command(op, token=tok)
    return Command(op)


class TokenBucket:
    """``rate_per_s`` commands sustained, ``burst`` at once; times in monotonic ns."""

    def __init__(self, rate_per_s: float, burst: int, now_ns: int):
        self.rate = rate_per_s
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t_ns = now_ns
        self.refused = 0

    def take(self, now_ns: int) -> bool:
        self.tokens = min(self.burst, self.tokens + max(0, now_ns - self.t_ns) / NS * self.rate)
        self.t_ns = now_ns
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        self.refused += 1
        return False


@dataclass
class ResetGuard:
    """An E-stop reset takes two steps: ask (a token valid for ``window_ns``), then confirm with it."""

    window_ns: int
    token: str | None = None
    expires_ns: int = 0

    def arm(self, now_ns: int) -> str:
        self.token = secrets.token_hex(8)
        self.expires_ns = now_ns + self.window_ns
        return self.token

    def confirm(self, token: str, now_ns: int) -> bool:
        """True once for the armed token before it expires; any attempt disarms."""
        ok = self.token is not None and secrets.compare_digest(token, self.token) and now_ns <= self.expires_ns
        self.token = None
        return ok


# ---- who may talk to the server --------------------------------------------------------------------
def split_host(host_header: str) -> tuple[str, str] | None:
    """``(name, port)`` of a Host header (``name`` lower case, IPv6 without brackets), None if malformed."""
    h = host_header.strip().lower()
    if not h or len(h) > 260 or any(c in h for c in "/@ \t\\"):
        return None
    if h.startswith("["):
        end = h.find("]")
        if end < 0:
            return None
        name, rest = h[1:end], h[end + 1:]
        port = rest[1:] if rest.startswith(":") else ""
        if rest and not rest.startswith(":"):
            return None
    else:
        name, _, port = h.partition(":")
    if port and not port.isdigit():
        return None
    return (name, port) if name else None


def _is_ip(name: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


def host_allowed(host_header: str | None, cfg: ConsoleConfig) -> bool:
    """The page is served under loopback names, IP literals (with ``allow_lan``) and ``allowed_hosts`` only:
    a DNS name pointing at this machine from someone else's page (DNS rebinding) is refused."""
    hp = split_host(host_header or "")
    if hp is None:
        return False
    name = hp[0]
    if is_loopback(name) or name in cfg.allowed_hosts:
        return True
    return cfg.allow_lan and _is_ip(name)


def origin_allowed(origin: str | None, host_header: str, cfg: ConsoleConfig) -> bool:
    """A WebSocket may be opened from the page's own origin (``http://<Host>``) or an ``allowed_origins`` one.
    No Origin header at all is refused too: every browser sends one, and a tool has no need of the page."""
    if not origin:
        return False
    o = origin.strip().lower()
    return o == "http://" + host_header.strip().lower() or o in cfg.allowed_origins


def refusal(host_header: str | None, origin: str | None, websocket: bool, cfg: ConsoleConfig) -> str | None:
    """Why a request is refused (None: allowed). Plain page loads need an allowed Host; a WebSocket
    upgrade also needs an allowed Origin."""
    if not host_allowed(host_header, cfg):
        return f"host {str(host_header)[:80]!r} is not one this console is served under (console.allowed_hosts)"
    if websocket and not origin_allowed(origin, host_header or "", cfg):
        return f"origin {str(origin)[:80]!r} may not open the console's WebSocket (console.allowed_origins)"
    return None
