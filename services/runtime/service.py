"""The small base every T2H service is built on.

A service:
- opens its Zenoh session from config (or is handed one, for in-process tests),
- declares a liveliness token ``t2h/<robot>/alive/<service>/<instance>``,
- declares its inputs: Zenoh callbacks only check the payload's length against its type's bound
  (an oversize payload is counted and never copied), keep a reference to it in a bounded buffer
  and wake the loop (no copy, no decoding, no Zenoh calls, no blocking in a callback),
- runs its loop on its own thread; the one copy out of Zenoh and the decoding happen there, only
  for the samples the loop takes (an image overwritten by a newer one is never copied), and a bad
  payload is counted, logged (rate-limited) and dropped,
- publishes :class:`~schemas.messages.Health` at ``health_rate_hz`` from a second thread,
- stops cleanly on SIGINT/SIGTERM: loop joined, declarations undeclared, session closed
  (a never-closed Zenoh session hangs the process at exit).
"""
from __future__ import annotations

import collections
import ctypes
import json
import logging
import signal
import threading
import time
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import zenoh

from t2h.schemas import keys
from t2h.schemas.codec import MAX_PAYLOAD_BYTES, DecodeError, Message, decode
from t2h.schemas.messages import MAX_FRAME_BYTES, Header, Health

from .clock import Clock, CycleMeter, Ticker
from .config import ServiceSettings, ZenohConfig, dump
from .healthfile import HealthFile
from .stats import Counters, LatencyWindow

if TYPE_CHECKING:
    from .requests import Requests

M = TypeVar("M", bound=Message)
log = logging.getLogger("t2h")


#: A password file longer than this is not a password file (bounded read).
MAX_PASSWORD_BYTES = 1024


def read_password(path: str) -> str:
    """The password in ``path`` (one line; surrounding whitespace dropped). Raises ValueError."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_PASSWORD_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"cannot read the password file {path}: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8").strip() if len(raw) <= MAX_PASSWORD_BYTES else ""
    except UnicodeDecodeError:
        text = ""
    if not text or "\n" in text:
        raise ValueError(f"password file {path}: expected one non-empty line of at most {MAX_PASSWORD_BYTES} bytes")
    return text


def apply_credentials(conf: zenoh.Config, user: str | None, password_file: str | None) -> None:
    """User/password authentication towards the router (``transport/auth/usrpwd``)."""
    if user is not None and password_file is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(read_password(password_file)))


#: Largest message Zenoh reassembles for us [bytes]: the largest payload any input accepts (a
#: tactile frame) and some room. Zenoh's default (1 GiB) would let any peer make every process
#: allocate that much for one fragmented message before a size check of ours could run.
MAX_ZENOH_MESSAGE_BYTES = MAX_FRAME_BYTES + 1024 * 1024
#: The same for a service that takes no images (every other message is under 64 KiB; a raw VGA
#: frame still fits, for tools that record them).
SMALL_ZENOH_MESSAGE_BYTES = 2 * 1024 * 1024


def zenoh_config(zc: ZenohConfig, max_message_bytes: int = MAX_ZENOH_MESSAGE_BYTES) -> zenoh.Config:
    """Translate a service's Zenoh settings into a ``zenoh.Config``: always a client of a router,
    reassembling at most ``max_message_bytes`` per message (``zenoh.options`` may say otherwise)."""
    conf = zenoh.Config.from_file(zc.config_file) if zc.config_file else zenoh.Config()
    # Set after the file, so that no file can make a service a peer or a listener (whose direct
    # links would bypass the router's access control), nor lift the reassembly bound by accident.
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("transport/link/rx/max_message_size", str(max_message_bytes))
    if zc.connect:
        conf.insert_json5("connect/endpoints", json.dumps(zc.connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast))
    # Wait for the router instead of failing: services may start before it.
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    apply_credentials(conf, zc.user, zc.password_file)
    for path, value in zc.options.items():
        conf.insert_json5(path, value)
    return conf


def close_session(session: zenoh.Session, timeout_s: float = 3.0, what: str = "session") -> bool:
    """Close a Zenoh session, but give up waiting after ``timeout_s``: on a loaded machine a close was
    seen to take many seconds (a router with connected clients, finalizers), and a process that has
    already stopped its work must still exit within its launcher's stop timeout. True if it closed."""
    done = threading.Event()

    def target() -> None:
        try:
            session.close()
        except Exception:  # closing an already broken session: nothing more to do
            pass
        finally:
            done.set()

    threading.Thread(target=target, name="zenoh-close", daemon=True).start()
    if not done.wait(timeout_s):
        log.warning("%s did not close within %.1f s; exiting anyway", what, timeout_s)
        return False
    return True


#: Allocations at least this large are mapped on their own and given back to the system when freed
#: [bytes]. glibc's default threshold grows with the largest block freed (up to 32 MiB), after which
#: a big payload (a hostile one as much as a frame) is served from the heap and its pages kept: the
#: process's memory would stay at its high-water mark after a flood.
MMAP_THRESHOLD_BYTES = 4 * 1024 * 1024
_M_MMAP_THRESHOLD = -3  # mallopt parameter (malloc.h)
TRIM_THRESHOLD_BYTES = 4 * 1024 * 1024
_M_TRIM_THRESHOLD = -1  # mallopt parameter (malloc.h)


def bound_allocator() -> bool:
    """Fix glibc's mmap threshold (Python's and Zenoh's buffers both come from malloc); True if set.
    Elsewhere (musl, macOS) nothing changes."""
    try:
        libc = ctypes.CDLL(None)
        # a fixed mmap threshold also freezes the trim threshold at 128 KiB: every frame-sized block
        # freed at the heap's top would be given back and faulted in again; keep up to 4 MiB
        trim = libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(trim)
    except (OSError, AttributeError):
        return False


def open_session(zc: ZenohConfig, max_message_bytes: int = MAX_ZENOH_MESSAGE_BYTES) -> zenoh.Session:
    return zenoh.open(zenoh_config(zc, max_message_bytes))


def open_tool_session(zc: ZenohConfig, timeout_s: float) -> zenoh.Session:
    """A session for a one-shot command (``t2h calibrate``, ``t2h health``): unlike a service, it
    fails after ``timeout_s`` when no router answers instead of waiting for one forever."""
    opts = {"connect/timeout_ms": str(max(1, int(timeout_s * 1000))), "connect/exit_on_failure": "true"}
    opts.update(zc.options)
    return zenoh.open(zenoh_config(zc.model_copy(update={"options": opts})))


class Received(Generic[M]):
    """A decoded sample: the message, its key, and the local ``time.monotonic()`` of arrival."""

    __slots__ = ("msg", "key", "recv_wall")

    def __init__(self, msg: M, key: str, recv_wall: float):
        self.msg = msg
        self.key = key
        self.recv_wall = recv_wall


class Input(Generic[M]):
    """One subscribed key. ``latest``: keep the newest sample only; ``fifo``: keep up to ``depth``.

    ``max_bytes``: the largest payload accepted on this key (default: the type's ``MAX_BYTES``),
    checked on the transport's length before anything is copied; the buffer therefore never holds
    more than ``depth * max_bytes``. The payload is copied out of Zenoh once, when the loop takes it.
    """

    def __init__(self, service: "Service", key: str, model: type[M], qos: keys.QoS, max_age_s: float | None,
                 max_bytes: int | None = None, wake: bool = True):
        self.service = service
        self.wake = wake  # False: a sample waits for the loop's next pass (an input read only now and then)
        self.key = key
        self.model = model
        self.max_age_s = max_age_s
        self.max_bytes = min(max_bytes or model.MAX_BYTES, MAX_PAYLOAD_BYTES)
        self.depth = 1 if qos.buffer == "latest" else qos.depth
        self._raw: collections.deque = collections.deque(maxlen=self.depth)
        self.received = 0
        self.last: Received[M] | None = None
        self._sub: Any = None
        self.paused = False

    # Runs on a Zenoh thread: check the length, keep a reference, wake; nothing else.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload
        n = len(payload)
        if n > self.max_bytes or n == 0:
            self.service.oversize_in(str(sample.key_expr), n, self.max_bytes)
            return
        if len(self._raw) == self.depth:
            self.service.counters.inc("dropped_in")
        self._raw.append((payload, str(sample.key_expr), time.monotonic()))
        self.received += 1
        if self.wake:
            self.service._wake.set()

    def _declare(self) -> None:
        self._sub = self.service.session.declare_subscriber(self.key, self._on_sample)

    def pause(self) -> None:
        """Stop receiving (undeclare: Zenoh no longer routes the key here) and drop what is buffered;
        for inputs a service needs only some of the time. ``last`` is kept."""
        if self.paused:
            return
        self.paused = True
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass
        self._raw.clear()

    def resume(self) -> None:
        """Receive again (declare the subscriber again)."""
        if not self.paused:
            return
        self.paused = False
        self._declare()

    def pending(self) -> int:
        """Samples buffered and not taken yet."""
        return len(self._raw)

    def take(self) -> list[Received[M]]:
        """Decode and return every buffered sample (oldest first); bad payloads are dropped."""
        out: list[Received[M]] = []
        while True:
            try:
                payload, key, t = self._raw.popleft()
            except IndexError:
                break
            self.service.counters.inc("msgs_in")
            try:
                # The one copy out of Zenoh (zenoh-python offers no view of a payload); a blob
                # message (image) then keeps a view of these bytes, nothing more is copied.
                msg = decode(payload.to_bytes(), self.model)
            except DecodeError as exc:
                self.service.decode_error(key, exc)
                continue
            rec = Received(msg, key, t)
            self.last = rec
            out.append(rec)
        return out

    def newest(self) -> Received[M] | None:
        """Decode what is buffered and return the newest valid sample seen so far (may be old)."""
        self.take()
        return self.last

    def fresh(self) -> Received[M] | None:
        """The newest sample if it is younger than ``max_age_s`` (simulated seconds), else None."""
        rec = self.newest()
        if rec is None:
            return None
        if self.max_age_s is not None and self.service.clock.age_s(rec.recv_wall) > self.max_age_s:
            return None
        return rec

    def age_s(self) -> float | None:
        return None if self.last is None else self.service.clock.age_s(self.last.recv_wall)


class Output:
    """A declared publisher with its own sequence numbers."""

    def __init__(self, service: "Service", key: str, qos: keys.QoS):
        self.service = service
        self.key = key
        self.qos = qos
        self.seq = 0
        self._pub = service.session.declare_publisher(key, **qos.publisher_kwargs())

    def header(self, stamp_ns: int | None = None) -> Header:
        h = Header(seq=self.seq, stamp_ns=self.service.clock.now_ns() if stamp_ns is None else stamp_ns,
                   source=self.service.instance)
        self.seq += 1
        return h

    def put(self, msg: Message) -> None:
        self._pub.put(msg.encode())
        self.service.counters.inc("msgs_out")

    def put_payload(self, payload: bytes | bytearray) -> None:
        """Publish an already encoded message (a sender that built its payload in place)."""
        self._pub.put(payload)
        self.service.counters.inc("msgs_out")

    def matching(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass


class Service:
    """Base class; subclasses set ``name``, implement :meth:`setup` and :meth:`loop`."""

    name = "service"
    #: Largest message Zenoh reassembles for this service [bytes]: a service that takes tactile
    #: frames sets :data:`MAX_ZENOH_MESSAGE_BYTES`; the others stay small, so a flood of huge
    #: messages costs them nothing (each input's own bound is checked on top, see :class:`Input`).
    max_message_bytes: int = SMALL_ZENOH_MESSAGE_BYTES

    def __init__(self, settings: ServiceSettings, session: zenoh.Session | None = None):
        self.settings = settings
        self.robot = settings.robot
        self.instance = settings.instance or self.name.replace("-", "_")
        self.clock = Clock(settings.clock.speed, settings.clock.epoch_ns)
        self.log = logging.getLogger(f"t2h.{self.name}")
        self.counters = Counters("msgs_in", "msgs_out", "decode_errors", "loop_overruns", "dropped_in", "oversize_in")
        self.latency: dict[str, LatencyWindow] = {}
        self.flags: list[str] = []  # replaced atomically by the loop; read by the health thread
        self.state = "starting"
        self._session_owned = session is None
        self.session: zenoh.Session | None = session
        self._inputs: list[Input] = []
        self._outputs: list[Output] = []
        self._tickers: list[Ticker] = []
        self._cycle = CycleMeter(self.clock)  # passes of a loop driven by wait()
        self._decls: list[Any] = []
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started_wall = time.monotonic()
        self._last_decode_log = 0.0
        self._last_oversize_log = 0.0
        self._health_file = HealthFile(settings.health_file)
        self._health_file_failed = False
        self.error: BaseException | None = None

    # ---- declarations (call from setup) -------------------------------------------------------
    def subscribe(self, key: str, model: type[M], qos: keys.QoS, max_age_s: float | None = None,
                  max_bytes: int | None = None, wake: bool = True) -> Input[M]:
        """An input on ``key``; ``max_bytes`` bounds its payloads (default: ``model.MAX_BYTES``);
        ``wake=False``: its samples do not wake a wait-driven loop."""
        inp: Input[M] = Input(self, key, model, qos, max_age_s, max_bytes, wake)
        inp._declare()
        self._inputs.append(inp)
        return inp

    def publisher(self, key: str, qos: keys.QoS) -> Output:
        out = Output(self, key, qos)
        self._outputs.append(out)
        return out

    def queryable(self, key: str, depth: int = 16) -> Any:
        """A queryable whose queries are read from the loop with ``try_recv()`` (reply there)."""
        q = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(depth))
        self._decls.append(q)
        return q

    def requests(self, key: str, model: type[M], depth: int = 16) -> "Requests[M]":
        """A request key served twice: as a subscriber (fire and forget) and as a queryable (ask
        and wait for the answer). Read both from the loop with :meth:`Requests.take`."""
        from .requests import Requests

        return Requests(self, key, model, depth)

    def ticker(self, rate_hz: float) -> Ticker:
        """A fixed-rate ticker on the service clock that ends with the service; its overruns and
        worst lateness are reported in health while the loop runs."""
        t = Ticker(self.clock, rate_hz, self._stop)
        self._tickers.append(t)
        return t

    def latency_window(self, name: str) -> LatencyWindow:
        return self.latency.setdefault(name, LatencyWindow())

    def oversize_in(self, key: str, n: int, limit: int) -> None:
        """A payload over its key's bound (or empty) arrived: counted and dropped, never copied.
        Runs on a Zenoh thread: counters and a rate-limited log only."""
        self.counters.inc("oversize_in")
        now = time.monotonic()
        if now - self._last_oversize_log > 1.0:
            self._last_oversize_log = now
            self.log.warning("dropped a payload of %d bytes on %s (bound %d; %d so far)", n, key, limit,
                             self.counters.get("oversize_in"))

    def decode_error(self, key: str, exc: Exception) -> None:
        self.counters.inc("decode_errors")
        now = time.monotonic()
        if now - self._last_decode_log > 1.0:  # rate-limited: a flood of garbage must not flood the log
            self._last_decode_log = now
            self.log.warning("dropped bad payload on %s: %s (%d so far)", key, exc, self.counters.get("decode_errors"))

    # ---- hooks ----------------------------------------------------------------------------
    def setup(self) -> None:
        """Declare inputs, outputs and queryables."""

    def loop(self) -> None:
        """The service's work; return when :meth:`stopping` is True."""
        while not self.wait(1.0):
            pass

    def teardown(self) -> None:
        """Release hardware; runs after the loop has ended, before the session closes."""

    def health_extra(self) -> tuple[dict[str, int], dict[str, float]]:
        """Service-specific counters and latency figures for the health message."""
        return {}, {}

    # ---- helpers for loops ---------------------------------------------------------------
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def stop_event(self) -> threading.Event:
        """Set when the service stops: for the worker threads a service runs beside its loop."""
        return self._stop

    def wait(self, sim_s: float, budget_s: float | None = None) -> bool:
        """Wait until an input arrives, ``sim_s`` simulated seconds pass, or stop; True if stopping.
        The pass since the previous wait is measured for health: a pass longer than ``budget_s``
        (default ``sim_s``, the loop's wake period) is an overrun."""
        self._cycle.end(sim_s if budget_s is None else budget_s)
        if self._stop.is_set():
            return True
        self._wake.wait(self.clock.to_wall(sim_s))
        self._wake.clear()
        self._cycle.begin()
        return self._stop.is_set()

    # ---- lifecycle -------------------------------------------------------------------------
    def _open_session(self) -> zenoh.Session:
        """Open the session on a helper thread: a client waits for its router as long as it takes,
        but the process must still answer SIGINT/SIGTERM meanwhile and say what it waits for."""
        zc = self.settings.zenoh
        box: dict = {}

        def target() -> None:
            try:
                box["session"] = open_session(zc, self.max_message_bytes)
            except BaseException as exc:  # handed to the caller
                box["error"] = exc

        t = threading.Thread(target=target, name=f"{self.name}-open", daemon=True)
        t.start()
        t0 = time.monotonic()
        warned = False
        while t.is_alive():
            t.join(0.1)
            if self._stop.is_set():
                raise StartAborted(f"stopped while waiting for a Zenoh router at {', '.join(zc.connect)}")
            if not warned and time.monotonic() - t0 > 2.0:
                warned = True
                self.log.warning("%s: waiting for a Zenoh router at %s (is `t2h router` running there?)",
                                 self.name, ", ".join(zc.connect) or "(no endpoint)")
        if "error" in box:
            raise box["error"]
        if warned:
            self.log.info("%s: connected after %.1f s", self.name, time.monotonic() - t0)
        return box["session"]

    def start(self) -> "Service":
        bound_allocator()
        self._health_file.clear()  # a predecessor's file (a restarted container) proves nothing
        if self.session is None:
            self.session = self._open_session()
        self.log.info("starting %s/%s with %s", self.name, self.instance, dump(self.settings))
        self._token = self.session.liveliness().declare_token(keys.alive(self.robot, self.name.replace("-", "_"), self.instance))
        self._health = self.publisher(keys.health(self.robot, self.name.replace("-", "_"), self.instance), keys.HEALTH)
        try:
            self.setup()
        except BaseException:
            self.stop()
            raise
        self.state = "ok"
        for target, tname in ((self._run_loop, "loop"), (self._run_health, "health")):
            t = threading.Thread(target=target, name=f"{self.name}-{tname}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _run_loop(self) -> None:
        try:
            self.loop()
        except BaseException as exc:  # a crashed loop must still stop the process cleanly
            self.error = exc
            self.log.exception("loop of %s failed", self.name)
        finally:
            self._stop.set()

    def _run_health(self) -> None:
        period = 1.0 / self.settings.health_rate_hz
        while not self._stop.wait(self.clock.to_wall(period)):
            try:
                msg = self.health_message()
                self._health.put(msg)
                self._beat_health_file(msg)
            except Exception:  # never let health reporting kill the service
                self.log.exception("health publication failed")

    def _beat_health_file(self, msg: Health) -> None:
        """Rewrite ``health_file`` (if set) while the loop thread runs and the session has a router:
        what a container healthcheck reads instead of asking Zenoh (runtime/healthfile.py)."""
        if not self._health_file:
            return
        loop = self._threads[0] if self._threads else None  # start() starts the loop thread first
        routers = list(self.session.info.routers_zid()) if self.session is not None else []
        if loop is None or not loop.is_alive() or not routers:
            return
        try:
            self._health_file.beat({"service": msg.service, "instance": msg.instance, "state": msg.state,
                                    "flags": msg.flags, "uptime_s": round(msg.uptime_s, 1), "router": str(routers[0])})
        except OSError as exc:
            if not self._health_file_failed:  # once: a full or read-only disk must not flood the log
                self._health_file_failed = True
                self.log.warning("cannot write the health file %s: %s", self._health_file.path, exc)

    def health_message(self) -> Health:
        counters = self.counters.snapshot()
        extra_c, extra_l = self.health_extra()
        counters.update(extra_c)
        lat: dict[str, float] = {}
        if self._tickers:
            counters["loop_overruns"] = counters.get("loop_overruns", 0) + sum(t.overruns for t in self._tickers)
            lat["loop_worst_late_ms"] = round(max(t.worst_late_s for t in self._tickers) * 1000.0, 3)
        if self._cycle.cycles:
            counters["loop_overruns"] = counters.get("loop_overruns", 0) + self._cycle.overruns
            lat["loop_worst_cycle_ms"] = round(self._cycle.worst_s * 1000.0, 3)
        for name, win in self.latency.items():
            for stat, v in win.summary().items():
                lat[f"{name}_{stat}"] = v
        lat.update(extra_l)
        flags = list(self.flags)
        return Health(
            header=self._health.header(),
            service=self.name.replace("-", "_"),
            instance=self.instance,
            state="degraded" if flags else self.state,
            uptime_s=self.clock.age_s(self._started_wall),
            counters=counters,
            latency_ms=lat,
            flags=flags,
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop, undeclare everything and close the session (if we opened it)."""
        self.state = "stopping"
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout_s)
        try:
            self.teardown()
        except Exception:
            self.log.exception("teardown of %s failed", self.name)
        for inp in self._inputs:
            try:
                if not inp.paused:
                    inp._sub.undeclare()
            except Exception:
                pass
        for out in self._outputs:
            out.undeclare()
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        if getattr(self, "_token", None) is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        if self._session_owned and self.session is not None:
            close_session(self.session, what=f"{self.name}'s Zenoh session")
            self.session = None
        self._health_file.clear()

    def run_forever(self) -> int:
        """Run until SIGINT/SIGTERM or until the loop ends; returns the process exit code."""
        def _on_signal(signum, _frame):
            self.log.info("received %s, stopping", signal.Signals(signum).name)
            self._stop.set()
            self._wake.set()

        signal.signal(signal.SIGINT, _on_signal)
        signal.signal(signal.SIGTERM, _on_signal)
        try:
            self.start()
        except StartAborted as exc:
            self.log.info("%s", exc)
            return 0
        except (ValueError, OSError, RuntimeError) as exc:
            self.log.error("%s could not start: %s", self.name, exc)
            return 2
        while not self._stop.wait(0.2):
            pass
        self.stop()
        self.log.info("%s stopped", self.name)
        return 1 if self.error else 0


class StartAborted(RuntimeError):
    """SIGINT/SIGTERM arrived before the service had started (e.g. while waiting for its router)."""

