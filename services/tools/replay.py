"""``t2h replay FILE``: republish a recording on Zenoh, and run it through the haptics and autonomy services.

Sources: an MCAP file of ``t2h record``, or an old tactile recording folder (index.csv + PNGs: its
frames). Messages are republished as they were recorded (same header: seq, stamp, source), in file
order, at the recorded timing scaled by ``--speed`` (``--speed 0``: no timing, as fast as the consumers
allow). ``--keys`` chooses the streams (patterns below ``t2h/<robot>/``); the default leaves out what
would act on a live system or confuse its monitors (``operator/**``, ``ctl/**``, ``health/**``):
name them to replay them.

``--services haptics[,autonomy]`` runs the recording through fresh services: a private router on a
free loopback port, the services started as children with the configuration recorded in the file
(``config/<section>`` metadata; ``--set haptics.alpha=500`` on top), and only their inputs replayed:
the tactile frames, the calibration and autonomy requests and the robot state, in lockstep
(:class:`Replayer`): each frame group (one frame per sensor) waits for the haptics feedback computed
from it, a calibration request for the calibration to start, and every message the autonomy reads
for the autonomy to have finished with it, so every run hands both services exactly the same
sequence of inputs. A lockstep replay has no real-time meaning, so the services' stale limits and
timeouts are lifted (:data:`NOT_REAL_TIME`). It collects, per frame group, the feedback f, p and
state, and every slip event, into ``--out`` (JSON), and:

- ``--compare [OTHER.json]`` plots this run's f against the recording's own f (or another run's) in
  one figure;
- ``--check EXPECTED.json`` exits 1 unless f of every frame group and every slip event are exactly
  the expected ones (the regression test of Algorithms 1-3; ``--write-expected`` regenerates it).

Usage::

    t2h replay session.mcap --keys 'tactile/**'                      # into a running system
    t2h replay recordings/press1 --services haptics --set haptics.alpha=500 --compare
    t2h replay tests/data/grasp_slip.mcap --services haptics,autonomy --check tests/data/grasp_slip.expected.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import zenoh

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, Message, decode
from t2h.schemas.messages import (
    AutonomyState,
    CalibrationRequest,
    CalibrationStatus,
    HapticFeedback,
    Header,
    Health,
    SlipEvent,
    TactileFrame,
)
from t2h.services.recorder import mcapfile
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session

DEFAULT_KEYS = ["tactile/**", "haptics/**", "autonomy/**", "robot/**", "sim/**"]
#: A lockstep replay has no real-time meaning: a stall of this machine, or the replay waiting for an
#: answer, must not make an input stale nor run out a timeout. The results are the recording's as long
#: as no such rule fired in it (the sample session is recorded with the tightening timeout off for that
#: reason; a recording in which one fired replays differently there). A user's --set still wins.
NOT_REAL_TIME = {"haptics": ["haptics.frame_max_age_ms=600000", "haptics.calibration_timeout_s=600",
                             # a group's second frame delayed by this machine is not late (it was not so in the
                             # recording): the pair waits for it (within the lockstep's ack timeout)
                             "haptics.pair_wait_ms=2000"],
                 "autonomy": ["autonomy.frame_max_age_ms=600000", "autonomy.contact_max_age_ms=600000",
                              "autonomy.robot_max_age_ms=600000", "autonomy.tighten_timeout_ms=600000"]}
#: Fresh services: nothing read from, or written to, the calibration a real system keeps on disk (a
#: replay must neither start from it nor overwrite it).
FRESH = {"haptics": ['haptics.calibration_store=""'], "autonomy": []}
#: --speed with --services: 0 = no timing at all, each message as soon as the previous one is answered.
SERVICES_SPEED = 0.0
#: How the lockstep sees the autonomy finish a step (observation only: no effect on its results).
#: (Every frame is handed over and waited for: the autonomy must take them while idle too.)
AUTONOMY_ACK = ["health_rate_hz=100", "autonomy.state_rate_hz=200", "autonomy.frames_while_idle=true"]
SERVICE_INPUTS = {"haptics": ["tactile/*/frame", "tactile/*/jpeg", "ctl/haptics/calibrate"],
                  "autonomy": ["tactile/*/frame", "tactile/*/jpeg", "robot/state", "ctl/autonomy/enable"]}


@dataclass
class Item:
    """One message to republish: ``log_ns`` when it was recorded (for the timing)."""

    key: str
    msg: Message
    log_ns: int


@dataclass
class Source:
    robot: str
    items: Iterator[Item]
    configs: dict[str, dict] = field(default_factory=dict)
    path: str = ""
    has_calibration_request: bool = False
    want: object = None  # key -> bool: the keys worth decoding (set by the replay)


def open_source(path: str, robot: str | None = None) -> Source:
    """An MCAP file or an old recording folder, as a stream of messages in recorded order."""
    p = Path(path)
    if p.is_dir():
        return _folder(p, robot)
    meta = {name: mcapfile.metadata_json(m) for name, m in mcapfile.read_metadata(p).items()}
    rec_robot = meta.get("t2h", {}).get("robot", "panda")
    configs = {n.split("/", 1)[1]: v for n, v in meta.items() if n.startswith("config/")}

    def items() -> Iterator[Item]:
        for rec in mcapfile.scan(p):
            if src.want is not None and not src.want(rec.key):
                continue
            try:
                msg = rec.decode()
            except DecodeError as exc:
                print(f"t2h replay: skipped a message on {rec.key}: {exc}", file=sys.stderr)
                continue
            if msg is not None:
                yield Item(rec.key, msg, rec.log_time)

    has_cal = any(True for _ in mcapfile.scan(p, topics={"/" + keys.calibrate(rec_robot)}))
    src = Source(rec_robot, items(), configs, str(p), has_cal)
    return src


def _folder(p: Path, robot: str | None) -> Source:
    import cv2

    from t2h.services.tactile.recording import read_index

    rows = read_index(p)
    meta_path = p / "recording.json"
    rec_robot = robot or (json.loads(meta_path.read_text()).get("robot", "panda") if meta_path.exists() else "panda")

    def items() -> Iterator[Item]:
        for row in rows:
            img = cv2.imread(str(p / row.file), cv2.IMREAD_UNCHANGED)
            if img is None:
                print(f"t2h replay: cannot read {row.file}; skipped", file=sys.stderr)
                continue
            h, w = img.shape[:2]
            msg = TactileFrame(header=Header(seq=row.seq, stamp_ns=row.stamp_ns, source="recording"),
                               sensor_id=row.sensor_id, height=h, width=w, pixel_format="gray8" if img.ndim == 2 else "bgr8",
                               frame_index=row.frame_index, data=img.tobytes())
            yield Item(keys.tactile_frame(rec_robot, row.sensor_id), msg, row.stamp_ns)

    return Source(rec_robot, items(), {}, str(p), False)


def matcher(robot: str, patterns: list[str]):
    exprs = [zenoh.KeyExpr(keys.below(robot, pat)) for pat in patterns]

    def match(key: str) -> bool:
        k = zenoh.KeyExpr(key)
        return any(e.includes(k) for e in exprs)

    return match


def service_overrides(section: str, config: dict) -> list[str]:
    """``--set`` items that give a service its recorded table (``haptics.alpha=1000.0`` ...)."""
    out: list[str] = []

    def walk(prefix: str, value) -> None:
        if value is None:
            return
        if isinstance(value, dict):  # a table: one --set per leaf (JSON objects are not TOML values)
            for k, v in value.items():
                walk(f"{prefix}.{k}", v)
            return
        out.append(f"{prefix}={json.dumps(value)}")

    for name, value in (config.get(section) or {}).items():
        walk(f"{section}.{name}", value)
    return out


# ---- collecting what the services publish ----------------------------------------------------------------
class Results:
    """The services' answers: feedback, slip events, calibration status, the per-sensor contact (counted:
    the autonomy reads it), and the autonomy's health and state (its lockstep acknowledgement). The
    callbacks only decode and append."""

    def __init__(self, session, robot: str, sensors: list[str]):
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.feedback: list[HapticFeedback] = []
        self.slips: list[SlipEvent] = []
        self.calibration: list[CalibrationStatus] = []
        self.contacts = 0
        self.autonomy_taken: list[tuple[int, int]] = []  # (health stamp, samples the autonomy has taken)
        self.autonomy_state_ns = 0  # stamp of its newest state message (published at the end of a step)
        subs = [(keys.haptic_feedback(robot), HapticFeedback, self.feedback), (keys.slip_event(robot), SlipEvent, self.slips),
                (keys.calibration_status(robot), CalibrationStatus, self.calibration)]
        self._subs = [session.declare_subscriber(k, self._cb(m, into)) for k, m, into in subs]
        self._subs += [session.declare_subscriber(keys.tactile_contact(robot, s), self._on_contact) for s in sensors]
        self._subs += [session.declare_subscriber(keys.health(robot, "autonomy", "autonomy"), self._on_health),
                       session.declare_subscriber(keys.autonomy_state(robot), self._on_state)]

    def _cb(self, model, into: list):
        def on(sample):
            try:
                msg = decode(sample.payload.to_bytes(), model)
            except DecodeError:
                return
            with self.changed:
                into.append(msg)
                self.changed.notify_all()
        return on

    def _on_contact(self, sample) -> None:
        with self.changed:
            self.contacts += 1

    def _on_health(self, sample) -> None:
        try:
            h = decode(sample.payload.to_bytes(), Health)
        except DecodeError:
            return
        with self.changed:
            # every sample it took from its inputs (decoded or not) or dropped from a full buffer
            self.autonomy_taken.append((h.header.stamp_ns, h.counters.get("msgs_in", 0) + h.counters.get("dropped_in", 0)))
            del self.autonomy_taken[:-20]
            self.changed.notify_all()

    def _on_state(self, sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), AutonomyState)
        except DecodeError:
            return
        with self.changed:
            self.autonomy_state_ns = max(self.autonomy_state_ns, st.header.stamp_ns)
            self.changed.notify_all()

    def autonomy_done(self, n: int) -> bool:
        """The autonomy has taken ``n`` samples and finished the step that took them: a health message
        counts them, and a state message (the end of a step) is stamped after that health message."""
        return any(taken >= n and self.autonomy_state_ns > stamp for stamp, taken in self.autonomy_taken)

    def wait(self, pred, timeout_s: float) -> bool:
        with self.changed:
            return self.changed.wait_for(pred, timeout_s)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def covers(fb: HapticFeedback, stamps: dict[str, int]) -> bool:
    return all(fb.frame_stamps_ns.get(s) == t for s, t in stamps.items())


def feedback_by_group(feedback: list[HapticFeedback], groups: list[dict[str, int]]) -> list[dict]:
    """For each frame group, the first feedback computed from exactly those frames (None if none)."""
    index: dict[tuple, HapticFeedback] = {}
    for fb in feedback:
        index.setdefault(tuple(sorted(fb.frame_stamps_ns.items())), fb)
    out = []
    for g in groups:
        fb = next((f for k, f in index.items() if all(dict(k).get(s) == t for s, t in g.items())), None) \
            if len(g) < 2 else index.get(tuple(sorted(g.items())))
        out.append({"stamps": g, "f": None if fb is None else fb.amplitude, "p": None if fb is None else fb.p,
                    "state": None if fb is None else fb.state})
    return out


def slip_rows(slips: list[SlipEvent]) -> list[dict]:
    return [{"sensor_id": s.sensor_id, "stamp_ns": s.header.stamp_ns, "slip_count": s.slip_count, "p_bar": s.p_bar,
             "zeta": s.zeta, "grasp_id": s.grasp_id} for s in slips]


# ---- the replay -------------------------------------------------------------------------------------------
def other_stream(robot: str, frame: TactileFrame) -> tuple[str, TactileFrame]:
    """The same pixels on the other tactile stream (raw <-> jpeg key), for the autonomy in lockstep: a
    JPEG is decoded exactly as the autonomy would decode it; a raw frame goes unchanged (a raw-encoded
    TactileFrame on the jpeg key)."""
    if frame.encoding == "jpeg":
        from t2h.services.runtime.images import frame_to_array

        img = frame_to_array(frame)
        raw = frame.model_copy(update={"encoding": "raw", "data": img.tobytes()})
        return keys.tactile_frame(robot, frame.sensor_id), raw
    return keys.tactile_jpeg(robot, frame.sensor_id), frame


class Replayer:
    """Publishes a source's matching messages in file order, at the recorded timing (``speed``).

    Lockstep (``results`` given): a frame group (one frame per sensor) goes to the haptics service and
    the next one waits for the feedback computed from it. With ``autonomy`` too, the autonomy gets its
    own copy of each frame on the other tactile stream (:func:`other_stream`, it reads that one), and
    every message it reads is handed over one at a time, each after the autonomy has finished with the
    previous one; a frame group reaches the autonomy before the haptics service, whose contact for it
    follows (the order a live system has on an idle machine). So both services see exactly the same
    sequence of inputs on every run.
    """

    def __init__(self, session, source: Source, match, speed: float, lockstep: Results | None,
                 ack_timeout_s: float, autonomy: bool = False):
        self.session = session
        self.source = source
        self.match = match
        self.speed = speed
        self.results = lockstep
        self.autonomy = autonomy and lockstep is not None
        self.ack_timeout_s = ack_timeout_s
        self.pubs: dict[str, object] = {}
        self.published = 0
        self.to_autonomy = 0
        self.groups: list[dict[str, int]] = []
        self.unacked = 0
        self._group: list[Item] = []
        self._t0_log: int | None = None
        self._t0_wall = 0.0
        self.stop = threading.Event()
        source.want = match
        robot = source.robot
        self.autonomy_keys = {keys.robot_state(robot), keys.autonomy_enable(robot)}
        self._robot_key = keys.robot_state(robot)
        self._robot_seen: tuple | None = None
        self.robot_skipped = 0

    def _pub(self, key: str):
        pub = self.pubs.get(key)
        if pub is None:
            spec = keys.spec_of(self.source.robot, key)
            qos = spec.qos if spec is not None else keys.STATE
            kwargs = qos.publisher_kwargs()
            if self.results is not None:
                # lockstep: every message is waited for, so none may be dropped under congestion (a frame
                # lost on a loaded machine left the autonomy one sample short: every later step then waited
                # out its ack timeout)
                kwargs["congestion_control"] = zenoh.CongestionControl.BLOCK
            pub = self.pubs[key] = self.session.declare_publisher(key, **kwargs)
        return pub

    def _due(self, log_ns: int) -> None:
        if self.speed <= 0:
            return
        if self._t0_log is None:
            self._t0_log, self._t0_wall = log_ns, time.monotonic()
        delay = self._t0_wall + (log_ns - self._t0_log) / 1e9 / self.speed - time.monotonic()
        if delay > 0:
            self.stop.wait(delay)

    def _put(self, key: str, msg: Message) -> None:
        self._pub(key).put(msg.encode())
        self.published += 1

    def _wait(self, pred) -> None:
        if not self.results.wait(pred, self.ack_timeout_s):
            self.unacked += 1

    def _autonomy_ack(self) -> None:
        """Wait until the autonomy has finished with everything it was sent (and every contact)."""
        with self.results.lock:
            n = self.to_autonomy + self.results.contacts
        self._wait(lambda: self.results.autonomy_done(n))

    def _to_autonomy(self, key: str, msg: Message) -> None:
        self._put(key, msg)
        self.to_autonomy += 1
        self._autonomy_ack()

    def _finish_group(self) -> None:
        """The haptics service gets the group; the next one waits for its feedback (and, with the
        autonomy, until the autonomy has taken the contacts computed from it)."""
        if not self._group:
            return
        stamps = {it.msg.sensor_id: it.msg.header.stamp_ns for it in self._group}
        for it in self._group:
            self._put(it.key, it.msg)
        self._group.clear()
        self.groups.append(stamps)
        if self.results is None:
            return
        self._wait(lambda: any(covers(f, stamps) for f in self.results.feedback[-50:]))
        if self.autonomy:
            self._autonomy_ack()

    def _request(self, item: Item) -> None:
        """A calibration request: published, then (lockstep) waited for until the calibration runs."""
        before = len(self.results.calibration) if self.results is not None else 0
        self._put(item.key, item.msg)
        if self.results is not None:
            self._wait(lambda: any(c.state == "calibrating" for c in self.results.calibration[before:]))

    def run(self) -> None:
        for item in self.source.items:
            if self.stop.is_set():
                break
            if not self.match(item.key):
                continue
            self._due(item.log_ns)
            msg = item.msg
            if isinstance(msg, TactileFrame):
                if self.results is None:
                    self._put(item.key, msg)  # plain replay: as it was
                    continue
                if any(g.msg.sensor_id == msg.sensor_id for g in self._group):
                    self._finish_group()
                if self.autonomy:
                    self._to_autonomy(*other_stream(self.source.robot, msg))
                self._group.append(item)
            elif isinstance(msg, CalibrationRequest):
                self._finish_group()
                self._request(item)
            elif self.autonomy and item.key == self._robot_key:
                # The autonomy acts on these fields of the robot state only (and on its age, which a
                # lockstep replay does not judge): a state that repeats them changes nothing, and is
                # not handed over (one acknowledged message less).
                seen = (msg.autonomy_allowed, msg.grasp_id, msg.gripper_width_m, msg.gripper_speed_mps)
                if seen == self._robot_seen:
                    self.robot_skipped += 1
                    continue
                self._robot_seen = seen
                self._to_autonomy(item.key, msg)
            elif self.autonomy and item.key in self.autonomy_keys:
                self._to_autonomy(item.key, msg)
            else:
                self._put(item.key, msg)
        self._finish_group()

    def close(self) -> None:
        for pub in self.pubs.values():
            pub.undeclare()


# ---- comparing ----------------------------------------------------------------------------------------------
def recorded_results(path: str, robot: str, groups: list[dict[str, int]]) -> dict | None:
    """The feedback and slips the recording itself holds (what the live services published then)."""
    if Path(path).is_dir():
        return None
    fb, slips = [], []
    for rec in mcapfile.scan(path, topics={"/" + keys.haptic_feedback(robot), "/" + keys.slip_event(robot)}):
        msg = rec.decode()
        (fb if isinstance(msg, HapticFeedback) else slips).append(msg)
    if not fb:
        return None
    return {"feedback": feedback_by_group(fb, groups), "slips": slip_rows(slips)}


def check(result: dict, expected: dict) -> list[str]:
    """Differences between two runs: f per frame group (exact) and the slip events (exact)."""
    problems = []
    exp = {json.dumps(r["stamps"], sort_keys=True): r for r in expected["feedback"]}
    got = {json.dumps(r["stamps"], sort_keys=True): r for r in result["feedback"]}
    missing = [k for k in exp if k not in got]
    if missing:
        problems.append(f"{len(missing)} expected frame groups were not replayed (first: {missing[0]})")
    for k, e in exp.items():
        g = got.get(k)
        if g is not None and (g["f"] != e["f"] or g["state"] != e["state"]):
            problems.append(f"frames {k}: f={g['f']!r} ({g['state']}), expected f={e['f']!r} ({e['state']})")
    if result["slips"] != expected["slips"]:
        problems.append(f"slip events differ: got {result['slips']}, expected {expected['slips']}")
    return problems


def plot_compare(runs: dict[str, dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    t0 = None
    for label, run in runs.items():
        pts = [(max(r["stamps"].values()), r["f"]) for r in run["feedback"] if r["f"] is not None and r["stamps"]]
        if not pts:
            continue
        t0 = min(p[0] for p in pts) if t0 is None else t0
        ax.plot([(t - t0) / 1e9 for t, _ in pts], [f for _, f in pts], label=label, lw=1.2)
        for s in run.get("slips", []):
            ax.axvline((s["stamp_ns"] - t0) / 1e9, color="tab:red", alpha=0.35, lw=1)
    ax.set_xlabel("time [s] (frame acquisition stamps)")
    ax.set_ylabel("haptic feedback f")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_services(args, source: Source, services: list[str]) -> dict:
    """Replay the recording's inputs through fresh services on a private router; return the results."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint]), "T2H_ROBOT": source.robot}
    logs = Path(args.logs or tempfile.mkdtemp(prefix="t2h-replay-"))
    speed = args.speed
    if speed not in (0.0, 1.0):  # the services' clock runs at the replay's pace
        env.update({"T2H_CLOCK__SPEED": repr(float(speed)), "T2H_CLOCK__EPOCH_NS": str(time.time_ns())})
    group = ProcessGroup(logs, env)
    session = results = replayer = None
    try:
        group.start("router", ["router", "--set", f'router.listen=["{endpoint}"]'])
        hcfg = source.configs.get("haptics", {}).get("haptics", {})
        frames_jpeg = hcfg.get("input") == "jpeg"  # the recorded stream the haptics service read
        sensors = list(hcfg.get("sensors") or ["left", "right"])
        for svc in services:
            sets = service_overrides(svc, source.configs.get(svc, {}))
            if svc == "haptics" and not source.has_calibration_request:
                sets.append("haptics.calibrate_on_start=true")  # nothing in the recording asks for it
            if svc == "autonomy":  # its own copy of the frames, on the other stream (see Replayer)
                sets += ["autonomy.input=" + ("raw" if frames_jpeg else "jpeg"), *AUTONOMY_ACK]
            sets += NOT_REAL_TIME[svc] + FRESH[svc]
            sets += [o for o in args.overrides if o.split("=")[0].split(".")[0] in (svc, "log_level")]
            group.start(svc, [svc, *sum((["--set", s] for s in sets), [])])
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        results = Results(session, source.robot, sensors)
        inputs = sorted({k for s in services for k in SERVICE_INPUTS[s]})
        replayer = Replayer(session, source, matcher(source.robot, inputs), speed, results, args.ack_timeout / (speed or 1.0),
                            autonomy="autonomy" in services)
        r = source.robot
        watched = [(keys.tactile_jpeg if frames_jpeg else keys.tactile_frame)(r, s) for s in sensors]
        if "autonomy" in services:
            watched += [(keys.tactile_frame if frames_jpeg else keys.tactile_jpeg)(r, s) for s in sensors]
            watched.append(keys.robot_state(r))
        deadline = time.monotonic() + 60
        while not all(replayer._pub(k).matching_status.matching for k in watched):
            # every service subscribed (Zenoh's matching status) before the first message goes out
            dead = group.dead()
            if dead or time.monotonic() > deadline:
                why = f"{dead[0].name} exited:\n{dead[0].tail()}" if dead else "services did not start within 60 s"
                raise RuntimeError(why)
            time.sleep(0.1)
        if "autonomy" in services:  # its counters start from what it has taken before the replay (nothing)
            results.wait(lambda: results.autonomy_taken and results.autonomy_state_ns, 10)
        t0 = time.monotonic()
        replayer.run()
        time.sleep(0.5)  # the last answers arrive
        with results.lock:
            fb, slips = list(results.feedback), list(results.slips)
        print(f"t2h replay: {replayer.published} messages, {len(replayer.groups)} frame groups in "
              f"{time.monotonic() - t0:.1f} s; {replayer.unacked} not acknowledged in time", file=sys.stderr)
        return {"source": source.path, "services": services, "settings": args.overrides,
                "unacked": replayer.unacked, "feedback": feedback_by_group(fb, replayer.groups),
                "slips": slip_rows(slips), "groups": replayer.groups}
    finally:
        if replayer is not None:
            replayer.close()
        if results is not None:
            results.close()
        if session is not None:
            session.close()
        codes = group.stop()
        bad = {k: v for k, v in codes.items() if v not in (0, None)}
        if bad:
            print(f"t2h replay: children that did not exit cleanly: {bad} (logs in {logs})", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h replay", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="an MCAP file of `t2h record`, or an old recording folder (index.csv + PNGs)")
    p.add_argument("--keys", help="comma-separated key patterns below t2h/<robot>/ to republish "
                   f"(default {','.join(DEFAULT_KEYS)})")
    p.add_argument("--speed", type=float, default=None, help="timing factor (2 = twice as fast; default 1); 0 = as "
                   "fast as the consumers allow. With --services: default 0 (lockstep only); another value also "
                   "runs the services' clock at that speed")
    p.add_argument("--robot", help="robot id of an old folder (default: its recording.json, else panda)")
    p.add_argument("--services", help="run the recording through fresh services: haptics or haptics,autonomy")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="with --services: a setting of a service on top of the recorded one (haptics.alpha=500)")
    p.add_argument("--ack-timeout", type=float, default=3.0, help="lockstep: wait this long for an answer [s]")
    p.add_argument("--out", help="with --services: results JSON (default out/replay/<name>.json)")
    p.add_argument("--compare", nargs="?", const="recorded", metavar="OTHER.json",
                   help="plot this run's f against the recording's own (or OTHER.json's) in one PNG")
    p.add_argument("--check", metavar="EXPECTED.json", help="exit 1 unless f per frame group and the slip events "
                   "are exactly EXPECTED's")
    p.add_argument("--write-expected", metavar="EXPECTED.json", help="write this run as the expectation of --check")
    p.add_argument("--logs", help="folder for the children's logs (default: a temporary one)")
    p.add_argument("--connect", help="router endpoint to publish to without --services (default: zenoh.connect "
                   "of $T2H_CONFIG / T2H_ZENOH__CONNECT, else tcp/127.0.0.1:7447)")
    args = p.parse_args(argv)
    if args.speed is None:
        args.speed = SERVICES_SPEED if args.services else 1.0
    if args.speed < 0 or args.speed > 100:
        p.error("--speed must be in [0, 100]")
    try:
        source = open_source(args.source, args.robot)
    except (OSError, ValueError) as exc:
        p.exit(2, f"t2h replay: {exc}\n")
    if args.services:
        services = [s.strip() for s in args.services.split(",") if s.strip()]
        unknown = [s for s in services if s not in SERVICE_INPUTS]
        if unknown:
            p.error(f"--services: {unknown} (choose from {sorted(SERVICE_INPUTS)})")
        try:
            result = run_services(args, source, services)
        except RuntimeError as exc:
            print(f"t2h replay: {exc}", file=sys.stderr)
            return 1
        out = Path(args.out or Path("out/replay") / (Path(args.source).stem + ".json"))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"t2h replay: results in {out}", file=sys.stderr)
        if args.write_expected:
            exp = {"source": Path(args.source).name, "services": services, "settings": args.overrides,
                   "feedback": result["feedback"], "slips": result["slips"]}
            Path(args.write_expected).write_text(json.dumps(exp, indent=1) + "\n")
            print(f"t2h replay: expectation written to {args.write_expected}", file=sys.stderr)
        if args.compare:
            other = recorded_results(args.source, source.robot, result["groups"]) if args.compare == "recorded" \
                else json.loads(Path(args.compare).read_text())
            if other is None:
                print("t2h replay: the recording holds no feedback to compare with; run once with --out A.json, "
                      "then again with --compare A.json", file=sys.stderr)
            else:
                png = out.with_suffix(".png")
                label = " ".join(args.overrides) or "recorded settings"
                plot_compare({"recorded" if args.compare == "recorded" else Path(args.compare).stem: other,
                              f"replay ({label})": result}, png, f"f per frame group: {Path(args.source).name}")
                print(f"t2h replay: comparison plot {png}", file=sys.stderr)
        if args.check:
            problems = check(result, json.loads(Path(args.check).read_text()))
            for line in problems[:20]:
                print("MISMATCH " + line, file=sys.stderr)
            print(f"t2h replay --check: {'FAILED' if problems else 'ok'} ({len(result['feedback'])} frame groups, "
                  f"{len(result['slips'])} slip events)", file=sys.stderr)
            return 1 if problems else 0
        return 0
    match = matcher(source.robot, [k.strip() for k in args.keys.split(",")] if args.keys else DEFAULT_KEYS)
    from t2h.services.runtime.config import ServiceSettings, load_settings

    conf = load_settings(ServiceSettings, os.environ.get("T2H_CONFIG")).zenoh
    if args.connect:
        conf = conf.model_copy(update={"connect": [args.connect]})
    session = open_session(conf)
    replayer = Replayer(session, source, match, args.speed, None, args.ack_timeout)
    import signal

    signal.signal(signal.SIGINT, lambda *_: replayer.stop.set())
    signal.signal(signal.SIGTERM, lambda *_: replayer.stop.set())
    try:
        replayer.run()
    finally:
        replayer.close()
        session.close()
    print(f"t2h replay: {replayer.published} messages republished", file=sys.stderr)
    return 0
