"""The commander's control cycle on a fake clock (:mod:`t2h.services.command.commander.logic`), with
the kinematic backend and no Zenoh: every input is handed to the core with an explicit arrival
time in integer ns, and cycles run every 5 ms (200 Hz) of that clock.

Held exactly, at the paper's values: the 100 ms watchdog (no controller state for 99 ms: still
driving; for 100 ms or 101 ms: zero twist and the gripper holds), the stamp check, a change of
source, the E-stop latch, the world's grip-force hold-over and the arbitration rules.
"""
from __future__ import annotations

import pytest

from t2h.schemas.messages import ControllerState, GraspTighten, Header
from t2h.services.command.commander.arbitration import GripperAction
from t2h.services.command.commander.backends import BACKENDS, BackendError, KinematicBackend, make_backend
from t2h.services.command.commander.config import CommanderConfig, CommanderSettings
from t2h.services.command.commander.logic import (
    CommanderCore,
    Cycle,
    apply,
    integration_step_s,
    measured_of,
    publish_every,
)
from t2h.services.runtime.config import load_settings

MS = 1_000_000  # ns
PERIOD = 5 * MS  # the control cycle at 200 Hz
T0 = 10_000 * MS  # where the fake clock starts (stamps are times since the epoch: not negative)


def config(*overrides: str) -> CommanderConfig:
    """The commander's table with ``--set``-style overrides (``commander.`` prefix optional)."""
    sets = [o if o.startswith("commander.") else f"commander.{o}" for o in overrides]
    return load_settings(CommanderSettings, overrides=sets, env={}).commander


class Rig:
    """A core and a kinematic backend on one fake clock (``now`` in ns)."""

    def __init__(self, *overrides: str, follow_world: bool | None = None):
        self.cfg = config(*overrides)
        self.core = CommanderCore(self.cfg, follow_world=follow_world)
        self.backend = KinematicBackend(self.cfg.kinematic)
        self.state = self.backend.read()
        self.now = T0
        self.seq = 0
        self.last: Cycle | None = None

    def sample(self, hand: str = "right", stamp_age_ns: int = 0, source: str = "quest_bridge", session: int = 0,
               **fields):
        """One controller sample arriving now (stamped ``stamp_age_ns`` ago)."""
        msg = ControllerState(header=Header(seq=self.seq, stamp_ns=self.now - stamp_age_ns, source=source),
                              hand=hand, app="test", session=session, **fields)
        self.seq += 1
        return self.core.controller(hand, msg, received_ns=self.now, stamp_now_ns=self.now)

    def cycle(self, tightens=()) -> Cycle:
        self.last = self.core.cycle(self.now, measured_of(self.state), tightens)
        self.state = apply(self.last, self.backend, PERIOD / 1e9)
        return self.last

    def run(self, ms: int, every_ms: int | None = 10, **fields) -> None:
        """``ms`` of cycles; a sample with ``fields`` every ``every_ms`` (None: silence)."""
        end = self.now + ms * MS
        while self.now < end:
            if every_ms is not None and self.now % (every_ms * MS) == 0:
                self.sample(**fields)
            self.cycle()
            self.now += PERIOD

    def teleop(self, session: int = 0, **fields) -> None:
        """Released once (the mapping's arming rule), then A held with ``fields``: driving."""
        self.run(50, button_a=False, session=session)
        self.run(100, button_a=True, session=session, **fields)
        assert self.last.decision.mode == "teleop"


DRIVE = {"linear_mps": (0.05, 0.0, 0.0), "index_trigger": 1.0}


# ---- the watchdog: exactly 100 ms ----------------------------------------------------------------
# (silence after the last sample [ms], mode, the arm moves): not at 99 ms, yes at 100 ms and 101 ms.
WATCHDOG = [(5, "teleop", True), (99, "teleop", True), (100, "watchdog", False), (101, "watchdog", False),
            (1000, "watchdog", False)]


@pytest.mark.parametrize("silence_ms,mode,moving", WATCHDOG)
def test_watchdog_trips_at_exactly_100_ms_of_silence(silence_ms, mode, moving):
    rig = Rig()
    assert rig.core.watchdog_ns == 100 * MS  # the paper's value is the default
    rig.teleop(**DRIVE)
    t_last = rig.now
    rig.sample(button_a=True, **DRIVE)  # the last sample
    rig.now = t_last + silence_ms * MS
    d = rig.cycle().decision
    assert d.mode == mode
    assert (d.linear_mps != (0.0, 0.0, 0.0)) == moving
    if not moving:
        assert d.linear_mps == d.angular_radps == (0.0, 0.0, 0.0) and not d.deadman
        assert "watchdog_tripped" in d.events
        assert d.gripper_action == GripperAction("stop", reason="watchdog")  # the fingers stop where they are


def test_first_watchdog_cycle_on_the_200_hz_grid():
    """Samples at 100 Hz, cycles every 5 ms; the last sample lands between two cycles (at +3 ms): the
    first cycle at or past 100 ms of silence trips it, the one before does not."""
    rig = Rig()
    rig.teleop(**DRIVE)
    rig.now += 3 * MS
    t_last = rig.now
    rig.sample(button_a=True, **DRIVE)
    rig.now += 2 * MS  # back on the grid
    modes = {}
    while rig.now <= t_last + 120 * MS:
        modes[(rig.now - t_last) // MS] = rig.cycle().decision.mode
        rig.now += PERIOD
    assert modes[97] == "teleop" and modes[102] == "watchdog"
    assert [m for m in modes.values() if m == "watchdog"] == ["watchdog"] * 4  # 102, 107, 112, 117


def test_after_a_trip_the_arm_stays_and_the_gripper_holds_its_width():
    rig = Rig("kinematic.gripper_start_width_m=0.05")
    rig.teleop(**DRIVE)  # moving along +x and closing
    assert rig.state.gripper_speed_mps < 0 and rig.state.linear_mps[0] > 0
    rig.run(200, every_ms=None)  # silence: tripped at 100 ms
    held = rig.state
    assert rig.core.mode == "watchdog"
    assert held.linear_mps == (0.0, 0.0, 0.0) and held.gripper_speed_mps == 0.0
    actions = []
    for _ in range(100):  # another 0.5 s
        rig.now += PERIOD
        actions.append(rig.cycle().decision.gripper_action)
    assert actions == [None] * 100  # no gripper command after the stop
    assert rig.state.position_m == held.position_m and rig.state.gripper_width_m == held.gripper_width_m
    assert "watchdog" in rig.core.message and rig.core.flags() == ["watchdog"]


def test_after_a_trip_held_controls_must_be_released_and_pressed_again():
    rig = Rig()
    rig.teleop(**DRIVE)
    rig.run(150, every_ms=None)
    rig.run(100, button_a=True, **DRIVE)  # the stream is back with A still held
    d = rig.last.decision
    assert d.mode == "idle" and d.linear_mps == (0.0, 0.0, 0.0)
    assert "watchdog_cleared" not in d.events  # (it was logged at the first fresh cycle)
    rig.run(20, button_a=False)
    rig.run(20, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "teleop"


def test_rearm_after_watchdog_can_be_switched_off():
    rig = Rig("safety.rearm_after_watchdog=false")
    rig.teleop(**DRIVE)
    rig.run(150, every_ms=None)
    rig.run(100, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "teleop"


def test_a_wider_watchdog_is_exact_too():
    rig = Rig("safety.watchdog_timeout_ms=250")
    rig.teleop(**DRIVE)
    t_last = rig.now
    rig.sample(button_a=True, **DRIVE)
    rig.now = t_last + 249 * MS
    assert rig.cycle().decision.mode == "teleop"
    rig.now = t_last + 250 * MS
    assert rig.cycle().decision.mode == "watchdog"


# ---- the stamp check ---------------------------------------------------------------------------
# (stamp age of every sample [ms], accepted): with max_command_stamp_age_ms = 200, older is missing.
STAMPS = [(0, True), (200, True), (201, False), (1000, False)]


@pytest.mark.parametrize("age_ms,accepted", STAMPS)
def test_old_stamps_are_dropped_and_count_as_missing(age_ms, accepted):
    rig = Rig("safety.max_command_stamp_age_ms=200")
    rig.run(50, button_a=False, stamp_age_ns=age_ms * MS)
    rig.run(200, button_a=True, stamp_age_ns=age_ms * MS, **DRIVE)
    assert (rig.last.decision.mode == "teleop") == accepted
    assert (rig.core.counts["old_samples_dropped"] > 0) == (not accepted)
    if not accepted:
        assert rig.last.decision.mode == "idle"  # never fresh: idle, not watchdog
        assert rig.core.received_age_ns(rig.now) <= 10 * MS  # they did arrive (reported as the last command age)


def test_stamp_check_is_off_by_default():
    rig = Rig()
    rig.run(50, button_a=False, stamp_age_ns=5000 * MS)
    rig.run(100, button_a=True, stamp_age_ns=5000 * MS, **DRIVE)
    assert rig.last.decision.mode == "teleop" and rig.core.counts["old_samples_dropped"] == 0


# ---- another source takes the hand ---------------------------------------------------------------
def test_a_new_source_must_press_the_deadman_again():
    rig = Rig()
    rig.teleop(session=1, **DRIVE)
    res = rig.sample(session=2, button_a=True, **DRIVE)
    assert res.source_change == (("quest_bridge", "test", 1), ("quest_bridge", "test", 2))
    rig.run(100, session=2, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "idle" and rig.core.counts["source_changes"] == 1
    rig.run(20, session=2, button_a=False)
    rig.run(20, session=2, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "teleop"


# ---- E-stop ------------------------------------------------------------------------------------
def test_estop_latches_until_an_explicit_reset_and_the_reset_moves_nothing():
    rig = Rig()
    rig.teleop(**DRIVE)
    assert rig.core.estop(True, "test") is True
    assert rig.core.estop(True, "again") is False  # already latched
    assert rig.core.mode_now() == "estop"  # at once, before the next cycle
    rig.run(10, button_a=True, **DRIVE)
    first = rig.last.decision
    rig.run(300, button_a=True, **DRIVE)  # the operator keeps driving: nothing moves
    d = rig.last.decision
    assert d.mode == "estop" and d.linear_mps == (0.0, 0.0, 0.0) and d.gripper == "stop"
    assert first.gripper == "stop" and rig.core.flags() == ["estop"]
    assert rig.state.linear_mps == (0.0, 0.0, 0.0)
    assert rig.core.estop(False, "checked") is True
    assert rig.core.mode_now() == "idle"
    rig.run(100, button_a=True, **DRIVE)  # held through the reset: still nothing
    assert rig.last.decision.mode == "idle" and rig.state.linear_mps == (0.0, 0.0, 0.0)
    rig.run(20, button_a=False)
    rig.run(20, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "teleop"


def test_estop_on_start():
    rig = Rig("safety.estop_on_start=true")
    assert rig.core.mode_now() == "estop" and "estop_on_start" in rig.core.message
    rig.run(50, button_a=False)
    rig.run(50, button_a=True, **DRIVE)
    assert rig.last.decision.mode == "estop"


# ---- the world's grip force --------------------------------------------------------------------
# (age of the newest world state at the cycle [ms], what the backend is told): fresh up to
# object_max_age_ms (200), then the last value is kept up to object_lost_ms (2000), then no world.
WORLD = [(0, (True, 5.0)), (200, (True, 5.0)), (201, (False, None)), (2000, (False, None)), (2001, (True, None))]


@pytest.mark.parametrize("age_ms,told", WORLD)
def test_world_grip_force_hold_over(age_ms, told):
    rig = Rig()
    rig.core.world(5.0, received_ns=T0)
    rig.now = T0 + age_ms * MS
    c = rig.cycle()
    assert (c.update_grip_force, c.grip_force_n) == told


def test_no_world_yet_means_fingers_decide_and_not_following_means_never_told():
    assert Rig().cycle().update_grip_force is True and Rig().cycle().grip_force_n is None
    assert Rig("follow_world=false").core.follow_world is False
    assert Rig(follow_world=False).cycle().update_grip_force is False


def test_a_late_world_keeps_the_grasp():
    rig = Rig("kinematic.gripper_start_width_m=0.03")
    rig.core.world(5.0, received_ns=T0)
    rig.cycle()  # the backend is told the force...
    rig.cycle()  # ...and the arbiter sees the grasp it reports
    assert rig.state.grasped and rig.core.arbiter.grasp_id == 1
    rig.now = T0 + 1500 * MS  # a 1.5 s gap in the world's stream
    rig.cycle()
    rig.cycle()
    assert rig.state.grasped and rig.core.arbiter.grasp_id == 1 and rig.core.arbiter.grasped  # the same grasp
    rig.now = T0 + 2100 * MS
    rig.cycle()
    rig.cycle()
    assert not rig.state.grasped and not rig.core.arbiter.grasped  # no world: the (open) fingers decide


# ---- arbitration -------------------------------------------------------------------------------
def _grasp(rig: Rig) -> None:
    """The operator closes on an object (the world reports force), then lets go of the trigger."""
    rig.run(50, button_a=False)
    rig.run(200, index_trigger=1.0)
    rig.core.world(5.0, received_ns=rig.now)
    rig.run(20, index_trigger=1.0)
    rig.run(20)
    rig.core.world(5.0, received_ns=rig.now)
    assert rig.core.arbiter.grasped


TIGHTEN = [  # (grasp id asked, operator opened first, applied)
    (1, False, True),
    (7, False, False),
    (1, True, False),
]


@pytest.mark.parametrize("grasp_id,opened,applied", TIGHTEN)
def test_tightening_rules(grasp_id, opened, applied):
    rig = Rig("kinematic.gripper_start_width_m=0.05")
    _grasp(rig)
    if opened:
        rig.run(20, grip_trigger=1.0)
        rig.run(20)
        rig.core.world(5.0, received_ns=rig.now)
        assert not rig.core.arbiter.autonomy_allowed
    width = rig.state.gripper_width_m
    req = GraspTighten(header=Header(seq=0, stamp_ns=rig.now, source="autonomy"), delta_m=0.002, grasp_id=grasp_id)
    d = rig.cycle([req]).decision
    if applied:
        assert d.gripper_action.kind == "move" and d.gripper_action.reason == "tighten"
        assert d.gripper_action.width_m == pytest.approx(width - 0.002)
        assert d.linear_mps == (0.0, 0.0, 0.0)  # tightening never moves the arm
    else:
        assert d.gripper_action is None and rig.core.message.startswith("tighten ignored")


def test_limits_and_the_workspace_box():
    rig = Rig("mapping.v_lin_max_mps=1.5", "kinematic.start_position_m=[0.5,0.0,0.7999]")
    rig.teleop(linear_mps=(1.2, -1.4, 0.5))
    d = rig.last.decision
    assert d.linear_mps[:2] == (0.1, -0.1)  # the safety limit, whatever the mapping let through
    assert d.linear_mps[2] == pytest.approx(0.0, abs=1e-9) and d.workspace_limited  # at the box's top


def test_published_command_and_loop_helpers():
    rig = Rig()
    rig.teleop(**DRIVE)
    f = rig.core.command_fields()
    assert f["deadman"] and f["linear_mps"] == (0.05, 0.0, 0.0) and f["gripper"] == "close"
    rig.core.stopped()
    f = rig.core.command_fields(stopped=True)
    assert f == {"linear_mps": (0.0, 0.0, 0.0), "angular_radps": (0.0, 0.0, 0.0), "deadman": False,
                 "gripper": "stop", "gripper_speed_mps": 0.0}
    assert rig.core.mode_now() == "stopped"
    assert integration_step_s(0.005, 200.0) == 0.005 and integration_step_s(3.0, 200.0) == 0.1
    assert integration_step_s(3.0, 10.0) == 0.5  # 5 periods when they are longer than 0.1 s
    assert publish_every(200.0, 100.0) == 2 and publish_every(100.0, 100.0) == 1


# ---- backends: one table, one model per kind ------------------------------------------------------
def test_each_backend_kind_has_its_table_typed_by_its_own_model():
    from typing import get_args

    fields = CommanderConfig.model_fields
    assert set(get_args(fields["backend"].annotation)) == set(BACKENDS)
    for kind, cls in BACKENDS.items():
        assert cls.name == kind
        assert fields[kind].annotation is cls.config_model
    cfg = config("backend=franky", 'franky.host="10.0.0.2"')
    assert cfg.backend_config.host == "10.0.0.2" and cfg.backend_class.real_time
    assert not config().backend_class.real_time and config().backend_class.follows_world


def test_make_backend_from_the_table():
    b = make_backend("kinematic", config("kinematic.gripper_start_width_m=0.04").kinematic)
    assert isinstance(b, KinematicBackend) and b.read().gripper_width_m == 0.04
    assert make_backend("kinematic").read().gripper_width_m == 0.08  # its defaults
    with pytest.raises(BackendError, match="unknown backend"):
        make_backend("ur5")
    with pytest.raises(TypeError):
        make_backend("franky", config().kinematic)  # another backend's table
