"""The simulated operators' behaviour (t2h.services.harness.sim_operator.logic), as pure logic on a toy world.

The toy world here is deliberately crude (a point TCP that follows the deadman twist, a gripper
closing at 5 mm/s, a vibration that grows with the squeeze, an object that comes along when the
squeeze is enough): it checks the operator's decisions, not the physics of ``t2h world``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2h.services.harness.sim_operator.logic import (
    PHASE_RULES,
    PHASES,
    PROFILES,
    Controls,
    DeadmanRearm,
    Observation,
    OperatorBrain,
    TaskPlan,
    TcpHistory,
    get_profile,
)
from t2h.services.sim import objects
from t2h.services.sim.scene import make_scene

DT = 1.0 / 60.0


class ToyWorld:
    """A point TCP, a 1-D gripper and one object; f = log10(1 + 1000 p) / 3 with p from the squeeze."""

    def __init__(self, name: str, need_mm: float = 1.0, detach_mm: float = 0.0, slip_at_s: float | None = None):
        self.spec = objects.get(name)
        self.scene = make_scene("paper")
        self.tcp = np.array([0.4, 0.0, 0.4])
        self.width = 0.08
        self.obj = np.array(self.scene.object_start(self.spec))
        self.obj0 = self.obj.copy()
        self.need = need_mm / 1000.0
        self.detach = detach_mm / 1000.0
        self.attached = self.spec.attached_at_start
        self.held = False
        self.offset = None
        self.slip_at = slip_at_s
        self.slip_loss = 0.0
        self.t = 0.0
        self.min_width = 1.0
        self.b_presses = 0
        self.modes = "teleop"

    def squeeze(self) -> float:
        around = self.held or (np.max(np.abs(self.tcp[:2] - self.obj[:2])) < 0.01
                               and abs(self.tcp[2] - max(0.025, self.obj[2])) < 0.02)
        return max(0.0, self.spec.width_m - self.width - self.slip_loss) if around else 0.0

    def f(self) -> float:
        p = min(1.0, 0.02 * self.squeeze() / 0.001)
        return math.log10(1 + 1000 * p) / 3

    def observe(self) -> Observation:
        return Observation(t=self.t, tcp_m=tuple(self.tcp), gripper_width_m=self.width, robot_mode="teleop",
                           f=self.f(), object_m=tuple(self.obj))

    def apply(self, c: Controls, dt: float) -> None:
        self.b_presses += int(c.button_b)
        if c.button_a:
            v = np.clip(np.array(c.linear_mps), -0.1, 0.1)
            v[np.abs(v) < 0.005] = 0.0
            self.tcp = self.tcp + v * dt
            self.tcp[2] = max(self.tcp[2], 0.02)
        if c.grip_trigger >= 0.5:
            self.width = min(0.07, self.width + 0.01 * dt)  # the commander opens to 70 mm
        elif c.index_trigger >= 0.5:
            around_limit = self.spec.width_m - 0.008 if self.squeeze() > 0 else 0.0
            self.width = max(around_limit, self.width - 0.005 * dt)
        self.min_width = min(self.min_width, self.width)
        if self.slip_at is not None and self.t >= self.slip_at and self.held:
            self.slip_at = None
            self.slip_loss = 0.0035  # the object rolls a little in the fingers: less squeeze
        sq = self.squeeze()
        if sq > 0 and not self.held and sq >= self.need:
            self.held, self.offset = True, self.obj - self.tcp
        if self.held:
            if sq < self.need * 0.5 or sq == 0:
                self.held, self.offset = False, None
                self.obj[2] = self.scene.rest_z(self.spec, self.obj[0], self.obj[1])
            elif self.attached:
                if self.tcp[2] + self.offset[2] - self.obj0[2] > 0.004:
                    if sq >= self.detach:
                        self.attached = False
                    else:  # slides off the berry, which stays on its stem
                        self.held, self.offset = False, None
            else:
                self.obj = self.tcp + self.offset
        self.t += dt

    def run(self, brain: OperatorBrain, limit_s: float = 200.0) -> None:
        while not brain.finished and self.t < limit_s:
            c = brain.step(self.observe(), DT)
            self.apply(c, DT)


def test_profiles_cover_the_paper_and_draw_reproducibly():
    assert {"experienced", "novice_1", "novice_2"} <= set(PROFILES)
    assert PROFILES["experienced"].experienced and not PROFILES["novice_1"].experienced
    e, n = PROFILES["experienced"], PROFILES["novice_1"]
    assert e.reaction_s < n.reaction_s and e.hand_speed_mps > n.hand_speed_mps and e.target_f < n.target_f
    a = e.draw(np.random.default_rng(3))
    b = e.draw(np.random.default_rng(3))
    c = e.draw(np.random.default_rng(4))
    assert a == b and a != c
    assert 0.08 <= a.reaction_s and 0.3 <= a.target_f <= 0.92 and a.hand_speed_mps <= 0.1
    with pytest.raises(ValueError, match="unknown operator profile"):
        get_profile("nobody")


def test_perception_is_delayed_by_the_reaction_time():
    brain = OperatorBrain(get_profile("experienced"), "plum", seed=1)
    delay = brain.traits.reaction_s
    seen = None
    for k in range(120):
        t = k * DT
        seen = brain.perceive(Observation(t=t, f=0.0 if t < 0.5 else 1.0))
    # At t = 120/60 = 2 s it has taken in the world as it was 'delay' seconds ago.
    assert seen is not None and abs(seen.t - (119 * DT - delay)) <= DT + 1e-9
    brain2 = OperatorBrain(get_profile("experienced"), "plum", seed=1)
    first = [brain2.perceive(Observation(t=k * DT, f=float(k))) for k in range(60)]
    assert first[0] is None  # nothing perceived before the reaction time has passed
    changed = next(i for i, o in enumerate(first) if o is not None)
    assert abs(changed * DT - delay) <= DT + 1e-9


@pytest.mark.parametrize("name", ["plum", "lime", "cup"])
def test_experienced_operator_completes_the_task_on_a_toy_world(name):
    w = ToyWorld(name)
    brain = OperatorBrain(get_profile("experienced"), name, seed=0)
    w.run(brain)
    assert brain.result == "placed", brain.summary()
    assert w.b_presses > 0  # calibrated first, with nothing touching
    assert w.scene.bowl.contains(w.obj[0], w.obj[1])
    phases = [e.what for e in brain.events]
    for p in ("calibrate", "approach", "descend", "close", "settle", "lift", "carry", "lower", "release", "done"):
        assert p in phases
    assert "detach" not in phases  # a free object needs no unplugging
    assert 10.0 < w.t < 90.0
    # It stopped squeezing at about its target: the squeeze is the target's plus the reaction overshoot.
    assert w.min_width < w.spec.width_m


def test_the_obstacle_is_passed_on_the_robot_side():
    plan, scene = TaskPlan(), make_scene("paper")
    wps = plan.carry_waypoints(scene)
    ox, oy = scene.obstacle.center_xy
    assert all(math.hypot(x - ox, y - oy) > scene.obstacle.radius_m + 0.05 for x, y, _ in wps)
    assert plan.carry_z_m < scene.obstacle.height_m  # below its top: around it, not over it
    assert scene.bowl.contains(*wps[-1][:2])


def test_close_stops_at_the_target_vibration_with_overshoot_from_the_reaction_delay():
    # Same person, same run traits except the delay: the slower one squeezes further.
    squeezes = {}
    for reaction in (0.1, 0.6):
        prof = get_profile("experienced")
        import dataclasses
        prof = dataclasses.replace(prof, reaction_s=reaction, reaction_sd_s=0.0, target_f_sd=0.0)
        w = ToyWorld("plum", need_mm=100.0)  # never held: it stays in the close/settle phases
        brain = OperatorBrain(prof, "plum", seed=5, calibrate=False)
        while brain.phase != "settle" and w.t < 60:
            w.apply(brain.step(w.observe(), DT), DT)
        assert brain.phase == "settle"
        squeezes[reaction] = w.spec.width_m - w.width
        assert w.f() >= prof.target_f - 0.02
    overshoot = squeezes[0.6] - squeezes[0.1]
    assert overshoot == pytest.approx(0.005 * 0.5, abs=0.0008)  # v_g x the extra 0.5 s of delay


def test_attached_object_is_detached_and_a_failed_pull_is_retried_harder():
    # The grape needs 5 mm of squeeze to come off its stem; the first grasp is lighter.
    w = ToyWorld("grape", need_mm=0.5, detach_mm=5.0)
    brain = OperatorBrain(get_profile("experienced"), "grape", seed=2)
    w.run(brain)
    assert brain.result == "placed", brain.summary()
    phases = [e.what for e in brain.events]
    assert "detach" in phases
    assert brain.attempts >= 2 or brain.regrips >= 1
    assert w.spec.width_m - w.min_width >= 0.005  # it ended up squeezing hard enough to detach it


def test_a_felt_slip_makes_the_operator_stop_and_squeeze_harder():
    w = ToyWorld("plum", need_mm=0.5)
    brain = OperatorBrain(get_profile("experienced"), "plum", seed=3)
    # Trigger the slip shortly after the lift starts.
    while brain.phase != "lift" and w.t < 80:
        w.apply(brain.step(w.observe(), DT), DT)
    assert brain.phase == "lift"
    w.slip_at = w.t + 0.3
    w.run(brain)
    assert brain.regrips >= 1
    details = [e.detail for e in brain.events if e.what == "close"]
    assert any("felt a slip" in d for d in details)
    assert brain.result == "placed"


def test_a_dropped_object_is_picked_up_again():
    w = ToyWorld("lime", need_mm=0.5)
    brain = OperatorBrain(get_profile("novice_1"), "lime", seed=4)
    while brain.phase != "carry" and w.t < 120:
        w.apply(brain.step(w.observe(), DT), DT)
    assert brain.phase == "carry"
    # It falls out of the fingers (the toy world opens them by itself).
    w.width = w.spec.width_m + 0.003
    w.held, w.offset = False, None
    w.obj[2] = w.scene.rest_z(w.spec, w.obj[0], w.obj[1])
    w.run(brain)
    assert brain.drops_seen >= 1 and brain.attempts >= 2
    assert brain.result == "placed", brain.summary()


def test_same_seed_same_run_different_seed_different_run():
    def run(seed):
        w = ToyWorld("plum")
        b = OperatorBrain(get_profile("novice_2"), "plum", seed=seed)
        w.run(b)
        return round(w.t, 4), round(w.min_width, 6), b.result

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_novices_are_slower_and_squeeze_harder_than_the_experienced_operator():
    def stats(profile):
        ts, ws = [], []
        for seed in range(3):
            w = ToyWorld("plum")
            b = OperatorBrain(get_profile(profile), "plum", seed=seed)
            w.run(b)
            assert b.result == "placed"
            ts.append(w.t)
            ws.append(w.min_width)
        return np.mean(ts), np.mean(ws)

    te, we = stats("experienced")
    tn, wn = stats("novice_1")
    assert tn > te * 1.2
    assert wn < we  # a smaller minimum opening: more compression


def test_gives_up_after_the_time_limit():
    w = ToyWorld("plum", need_mm=100.0)  # can never be held
    brain = OperatorBrain(get_profile("experienced"), "plum", seed=0, max_duration_s=20.0)
    w.run(brain, limit_s=40.0)
    assert brain.finished and brain.result in ("timeout", "gave_up")
    assert brain.step(w.observe(), DT) == Controls()


def test_letting_go_of_a_wide_object_waits_only_as_far_as_the_gripper_opens():
    # The Tetra Pak box (53 mm) seen a little wider: size + margin is beyond the 70 mm 'open' stop.
    w = ToyWorld("box", need_mm=0.5)
    brain = OperatorBrain(get_profile("experienced"), "box", seed=0)
    brain.est_width_m = 0.06
    w.run(brain)
    assert brain.result == "placed", brain.summary()


def test_object_and_hand_are_compared_at_the_same_instant():
    # The object stream lags the robot stream by 0.1 s while the hand carries the plum at ~6 cm/s:
    # compared naively that is a 6 mm "slide"; compared at the object's stamp it is none.
    import collections

    class Lagged(ToyWorld):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.hist = collections.deque(maxlen=40)

        def observe(self):
            self.hist.append((self.t, tuple(self.tcp), tuple(self.obj)))
            t_obj, tcp_then, obj_then = self.hist[0] if len(self.hist) < 7 else self.hist[-7]
            return Observation(t=self.t, tcp_m=tuple(self.tcp), gripper_width_m=self.width, robot_mode="teleop",
                               f=self.f(), object_m=obj_then, tcp_at_object_m=tcp_then)

    w = Lagged("plum", need_mm=0.5)
    brain = OperatorBrain(get_profile("experienced"), "plum", seed=3)
    w.run(brain)
    assert brain.result == "placed" and brain.regrips == 0, brain.summary()

    hist = TcpHistory()
    assert hist.at(5) is None
    for stamp, pos in ((0, (0.0, 0.0, 0.0)), (10, (1.0, 2.0, 0.0)), (10, (9.0, 9.0, 9.0)), (20, (1.0, 2.0, 4.0))):
        hist.add(stamp, pos)  # the repeated stamp 10 is ignored
    assert hist.at(5) == (0.5, 1.0, 0.0)
    assert hist.at(15) == (1.0, 2.0, 2.0)
    assert hist.at(-1) == (0.0, 0.0, 0.0) and hist.at(99) == (1.0, 2.0, 4.0)


def test_every_phase_has_one_handler_in_the_dispatch_table():
    assert set(PHASE_RULES) == set(PHASES) and len(PHASES) == len(set(PHASES))
    for phase, rule in PHASE_RULES.items():
        name = rule.handler.__name__
        assert name == f"_on_{phase}" or (phase in ("done", "failed") and name == "_on_finished"), (phase, name)
        assert getattr(OperatorBrain, name) is rule.handler
    # the deadman is held from the first motion on; only the terminal phases and the start let go
    assert {p for p, r in PHASE_RULES.items() if not r.deadman} == {"wait", "calibrate", "done", "failed"}
    assert {p for p, r in PHASE_RULES.items() if r.holding} == {"detach", "lift", "carry", "lower"}
    # every handler answers a full observation (a phase set by hand, as after any transition)
    for phase in PHASES:
        brain = OperatorBrain(get_profile("experienced"), "plum", seed=0)
        w = ToyWorld("plum")
        for _ in range(40):  # past the reaction delay: the world is in view
            brain.step(w.observe(), DT)
            w.t += DT
        brain.phase, brain.phase_t = phase, w.t - 5.0
        c = brain.step(w.observe(), DT)
        assert isinstance(c, Controls)
        assert c.button_a == PHASE_RULES[phase].deadman or c == Controls(), (phase, c)


#: Event logs (phase, simulated s) of three seeded runs on the toy world: the behaviour as pinned when
#: the brain's phase if-chain became one handler per phase. A change here is a change of behaviour.
PINNED_RUNS = {
    ("plum", "experienced", 0, (), None): [
        ("calibrate", 0.267), ("approach", 3.033), ("descend", 8.2), ("close", 9.783), ("settle", 12.917),
        ("lift", 13.533), ("carry", 15.683), ("lower", 23.533), ("release", 25.15), ("retreat", 27.667),
        ("done", 28.717)],
    ("grape", "experienced", 2, (("need_mm", 0.5), ("detach_mm", 5.0)), None): [
        ("calibrate", 0.267), ("approach", 3.033), ("descend", 14.383), ("close", 16.25), ("settle", 19.033),
        ("detach", 19.283), ("close", 19.883), ("settle", 20.383), ("detach", 20.517), ("lift", 21.217),
        ("carry", 22.767), ("lower", 30.683), ("release", 32.85), ("retreat", 35.3), ("done", 36.533)],
    ("lime", "novice_1", 4, (("need_mm", 0.5),), "carry"): [
        ("calibrate", 0.4), ("approach", 3.167), ("descend", 10.967), ("close", 13.567), ("settle", 21.967),
        ("lift", 23.433), ("carry", 27.15), ("recover", 27.567), ("approach", 29.067), ("descend", 30.367),
        ("close", 33.05), ("settle", 40.483), ("lift", 41.95), ("carry", 44.45), ("lower", 55.233),
        ("release", 57.85), ("retreat", 60.45), ("done", 61.683)],
}


@pytest.mark.parametrize("run", list(PINNED_RUNS), ids=lambda r: f"{r[0]}-{r[1]}-{r[2]}")
def test_same_seed_same_controls_as_pinned(run):
    name, profile, seed, world_kw, drop_in = run
    w = ToyWorld(name, **dict(world_kw))
    brain = OperatorBrain(get_profile(profile), name, seed=seed)
    controls, dropped = [], False
    while not brain.finished and w.t < 200:
        if drop_in is not None and brain.phase == drop_in and not dropped:
            dropped = True  # it falls out of the fingers
            w.width = w.spec.width_m + 0.003
            w.held, w.offset = False, None
            w.obj[2] = w.scene.rest_z(w.spec, w.obj[0], w.obj[1])
        c = brain.step(w.observe(), DT)
        controls.append(c)
        w.apply(c, DT)
    assert [(e.what, e.t) for e in brain.events] == PINNED_RUNS[run]
    # and the controls themselves repeat exactly with the same seed
    again = OperatorBrain(get_profile(profile), name, seed=seed)
    w2 = ToyWorld(name, **dict(world_kw))
    dropped = False
    for c in controls:
        if drop_in is not None and again.phase == drop_in and not dropped:
            dropped = True
            w2.width = w2.spec.width_m + 0.003
            w2.held, w2.offset = False, None
            w2.obj[2] = w2.scene.rest_z(w2.spec, w2.obj[0], w2.obj[1])
        c2 = again.step(w2.observe(), DT)
        assert c2 == c
        w2.apply(c2, DT)


def test_b_waits_until_the_robot_receives_the_controller():
    # Until the robot state shows the commander has this controller's stream, a press would be lost
    # (it ignores a button first seen held): the operator waits, hands off, then presses B.
    brain = OperatorBrain(get_profile("experienced"), "plum", seed=0)
    w = ToyWorld("plum")
    sent = []
    for k in range(300):
        obs = w.observe()
        obs = Observation(**{**obs.__dict__, "controls_seen": w.t >= 2.0})
        sent.append((w.t, brain.step(obs, DT)))
        w.t += DT
    first_b = next(t for t, c in sent if c.button_b)
    assert all(c == Controls() for t, c in sent if t < first_b)
    # perceived a reaction time later; the step that sees it enters "calibrate", the next one presses
    assert 2.0 + brain.traits.reaction_s <= first_b <= 2.0 + brain.traits.reaction_s + 3 * DT


def test_an_unanswered_deadman_is_let_go_briefly_and_pressed_again():
    r = DeadmanRearm()
    held = Controls(button_a=True, linear_mps=(0.0, 0.0, 0.01))
    out = [(k * DT, r.filter(held, k * DT, "teleop" if k * DT < 1.0 else "watchdog")) for k in range(150)]
    let_go = [t for t, c in out if c == Controls()]
    assert let_go, "never let go"
    assert let_go[0] == pytest.approx(1.0 + DeadmanRearm.UNANSWERED_S, abs=2 * DT)
    # one short release, then pressed again; again after another unanswered half second
    first = [t for t in let_go if t < let_go[0] + 0.3]
    assert first[-1] - first[0] == pytest.approx(DeadmanRearm.RELEASE_S, abs=2 * DT)
    assert all(c == held for t, c in out if t < 1.0 + DeadmanRearm.UNANSWERED_S - DT)
    assert r.filter(held, 10.0, "teleop") == held and r.filter(held, 10.1, None) == held
