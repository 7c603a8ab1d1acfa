"""``t2h sample-session OUT.mcap``: record the small session the replay regression test uses.

The simulated system, every service its own process on a private loopback router: two sim DIGITs
(30 fps, JPEG stream only, to keep the file small: the haptics and autonomy read that stream), the
haptics service (K = 30 noise frames, so the calibration is short), the autonomy, the commander
(kinematic, the gripper open around the grape) and the world (the grape on its stem), with
``t2h record`` writing everything. The operator is played here through the controller stream, as in
the grape test: B to calibrate with nothing touching, the index trigger until the vibration says
"held" (a gentle grasp), then A and an upward motion: the grape slips, the autonomy sees it and
tightens. The recording stops a second after the first slip event (or gives up after 20 s of lift).

Then, unless ``--no-expect``, the recording is replayed through fresh haptics and autonomy services
(:mod:`t2h.services.tools.replay`) and that run written as the expectation (``OUT`` with
``.expected.json``); the command says whether it equals what the live services published.

Regenerate the test data with one command (docs/recording.md)::

    t2h sample-session tests/data/grasp_slip.mcap
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import CalibrationStatus, ControllerState, HapticFeedback, Header, RobotState, SlipEvent
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session
from t2h.services.sim import objects
from t2h.services.sim.scene import make_scene

ROBOT = "panda"
GENTLE_AMPLITUDE = 0.655  # the vibration at which a gentle grasp of the grape stops closing (the grape test)
LIFT_MPS = 0.015
#: what the live services run with; the replay takes the same from the file's metadata
HAPTICS = ["haptics.input=jpeg", "haptics.k_noise=30", 'haptics.calibration_store=""']
#: the tightening timeout (a real-time rule) off, so the outcome does not hinge on timing the lockstep
#: replay does not keep: the autonomy re-references when the gripper shows the tightening, or never
AUTONOMY = ["autonomy.input=jpeg", "autonomy.tighten_timeout_ms=600000"]


class Latest:
    def __init__(self, session, key: str, model):
        self.msgs: list = []
        self.model = model
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        try:
            self.msgs.append(decode(sample.payload.to_bytes(), self.model))
        except DecodeError:
            pass

    def last(self):
        return self.msgs[-1] if self.msgs else None

    def close(self) -> None:
        self._sub.undeclare()


class Hand:
    """The right controller at 60 Hz; ``set`` changes what it holds."""

    def __init__(self, session):
        self.pub = session.declare_publisher(keys.controller_state(ROBOT, "right"), **keys.CONTROL.publisher_kwargs())
        self.state: dict = {}
        self.seq = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def set(self, **kw) -> None:
        self.state = dict(kw)

    def _run(self) -> None:
        while not self._stop.wait(1 / 60):
            msg = ControllerState(header=Header(seq=self.seq, stamp_ns=time.time_ns(), source="sample_session"),
                                  hand="right", app="sample", **self.state)
            self.seq += 1
            self.pub.put(msg.encode())

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.pub.undeclare()


def wait(pred, timeout_s: float, what: str, group: ProcessGroup) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        dead = group.dead()
        if dead:
            raise RuntimeError(f"{dead[0].name} exited:\n{dead[0].tail()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.01)


def record_session(out: Path, logs: Path) -> None:
    spec = objects.get("grape")
    start = make_scene("grasp").gripper_start(spec)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    group = ProcessGroup(logs, {"T2H_ZENOH__CONNECT": json.dumps([endpoint]), "T2H_ROBOT": ROBOT})
    sets = lambda items: sum((["--set", s] for s in items), [])  # noqa: E731
    session = hand = None
    cols = []
    try:
        group.start("router", ["router", "--set", f'router.listen=["{endpoint}"]'])
        group.start("world", ["world", *sets(["world.object=grape", "world.scene=grasp"])])
        group.start("commander", ["commander", *sets([
            f"commander.kinematic.start_position_m={list(start.position_m)}",
            f"commander.kinematic.start_orientation_xyzw={list(start.orientation_xyzw)}",
            f"commander.kinematic.gripper_start_width_m={start.width_m}"])])
        group.start("sensor", ["sensor", *sets(["sensor.default.driver=sim", "sensor.default.fps=30",
                                                 "sensor.publish_raw=false", "sensor.publish_jpeg=true"])])
        group.start("haptics", ["haptics", *sets(HAPTICS)])
        group.start("autonomy", ["autonomy", *sets(AUTONOMY)])
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        fb = Latest(session, keys.haptic_feedback(ROBOT), HapticFeedback)
        robot = Latest(session, keys.robot_state(ROBOT), RobotState)
        cal = Latest(session, keys.calibration_status(ROBOT), CalibrationStatus)
        slips = Latest(session, keys.slip_event(ROBOT), SlipEvent)
        cols = [fb, robot, cal, slips]
        hand = Hand(session)
        wait(lambda: fb.last() is not None and not fb.last().stale_sensors and robot.last() is not None, 60,
             "every service up", group)
        group.start("record", ["record", str(out), "--set", "record.overwrite=true",
                               *sum((["--service-set", s] for s in HAPTICS + AUTONOMY), [])])
        time.sleep(1.0)  # the recorder is subscribed
        hand.set(button_b=True)
        time.sleep(0.15)
        hand.set()
        wait(lambda: any(m.state == "calibrated" for m in cal.msgs), 20, "calibrated", group)
        hand.set(index_trigger=1.0)
        wait(lambda: fb.last().amplitude >= GENTLE_AMPLITUDE, 30, "a gentle grasp", group)
        hand.set()
        wait(lambda: robot.last().gripper_speed_mps == 0.0, 5, "gripper stopped", group)
        time.sleep(0.8)  # the autonomy takes its references
        hand.set(button_a=True, linear_mps=(0.0, 0.0, LIFT_MPS))
        try:
            wait(lambda: slips.msgs, 20, "a slip event", group)
        finally:
            time.sleep(1.0)
            hand.set()
        print(f"sample-session: {len(slips.msgs)} slip event(s) recorded", file=sys.stderr)
    finally:
        if hand is not None:
            hand.close()
        for c in cols:
            c.close()
        if session is not None:
            session.close()
        codes = group.stop()
        bad = {k: v for k, v in codes.items() if v not in (0, None)}
        if bad:
            print(f"sample-session: unclean exits {bad} (logs in {logs})", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h sample-session", description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", default="tests/data/grasp_slip.mcap", help="the MCAP file to write")
    p.add_argument("--logs", default="out/sample-session/logs", help="the children's logs")
    p.add_argument("--no-expect", action="store_true", help="do not write the replay expectation")
    p.add_argument("--attempts", type=int, default=3, help="record again (up to this often) while the replay "
                   "does not reproduce what the live services published")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from .replay import check, recorded_results
    from .replay import main as replay

    for attempt in range(1, args.attempts + 1):
        try:
            record_session(out, Path(args.logs))
        except RuntimeError as exc:
            print(f"sample-session failed: {exc}", file=sys.stderr)
            return 1
        print(f"sample-session: {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
        if args.no_expect:
            return 0
        expected = out.with_suffix(".expected.json")
        result_path = Path(args.logs).parent / "replay.json"
        rc = replay([str(out), "--services", "haptics,autonomy", "--write-expected", str(expected),
                     "--out", str(result_path), "--compare"])
        if rc != 0:
            return rc
        result = json.loads(result_path.read_text())
        live = recorded_results(str(out), ROBOT, result["groups"])
        problems = check(result, live) if live is not None else ["no live feedback recorded"]
        if not problems and result["slips"]:
            print(f"sample-session: the replay reproduces the live feedback ({len(result['feedback'])} frame "
                  f"groups) and slip events ({len(result['slips'])}) exactly", file=sys.stderr)
            return 0
        print(f"sample-session: attempt {attempt}: the replay differs from the live run ({problems[:2]})",
              file=sys.stderr)
    return 1
