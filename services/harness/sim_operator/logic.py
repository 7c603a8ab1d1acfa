"""The simulated operators' behaviour, pure: profiles, what they perceive, what they do.

A simulated operator acts only on what a real operator has:

- the vibration of the controller (:class:`~schemas.messages.HapticFeedback` amplitude f),
- what they see: the robot moving (:class:`~schemas.messages.RobotState`: the gripper's position and
  how far its fingers are open; whether the robot receives their controller at all) and the object
  (:class:`~schemas.messages.ObjectState`: its position only; never the world's internal flags such
  as ``slipping`` or ``grip_force_n``),
- what they know of the object by looking at it (its size, whether it hangs on a stem or is
  plugged in: :mod:`t2h.services.sim.objects`),

and produce the inputs of a Quest controller (:class:`Controls`): A held = deadman with the hand's
velocity, index trigger = close at v_g while held, grip trigger = open, B = calibration request.

The task (the paper's): press B (calibrate, nothing touching), approach the object from above,
descend, close until the vibration reaches the operator's own target amplitude, unplug / detach
where needed (pull up slowly until the object visibly comes along), lift, carry it around the
obstacle (the mustard bottle) to the bowl, lower, open, move away.

What differs between operators (:class:`OperatorProfile`): the reaction delay (everything the
operator perceives is delayed by it), how fast and how steadily they move the hand (a P-controller
towards the next waypoint plus tremor), how hard they squeeze for a given vibration (the
amplitude at which they let go of the back trigger), when they notice a slip (a relative drop of
the vibration), how much harder they squeeze after one, whether they pre-close the gripper while
approaching, how long they check a grasp before lifting.

:class:`OperatorBrain` is stepped with the simulated time and an :class:`Observation` and returns
a :class:`Controls`; each phase of the task has its own handler, chosen from :data:`PHASE_RULES`.
No Zenoh, no clock: seeded, the same seed and the same observations give the same controls. The
process around it is :mod:`.service` (``t2h sim-operator``).
"""
from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from t2h.schemas.types import Vec3
from t2h.services.sim import objects
from t2h.services.sim.scene import Scene, make_scene


# ----------------------------------------------------------------------------------------------
# Profiles
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OperatorProfile:
    """How one (simulated) person operates. Times in s, speeds in m/s, amplitudes in [0, 1].

    ``*_sd`` fields are the run-to-run spread: each run draws its own value from a normal
    distribution around the mean (seeded), as a person is not the same twice.
    """

    name: str
    experienced: bool
    reaction_s: float  # perception-to-action delay
    reaction_sd_s: float
    hand_gain_per_s: float  # hand velocity = gain * distance to the waypoint (capped)
    hand_speed_mps: float  # the fastest they move the hand (per axis, before the commander's limits)
    hand_speed_sd: float  # relative
    tremor_mps: float  # velocity noise of the hand (smoothed), per axis
    target_f: float  # vibration at which they stop closing
    target_f_sd: float
    slip_drop: float  # relative drop of the vibration they notice as a slip (0.3 = f below 70 % of the hold level)
    regrip_extra_f: float  # after a noticed slip they squeeze until f has grown by this ...
    regrip_s: float  # ... and for at least this long
    extra_squeeze_s: float  # they keep closing this long after the vibration reached their target
    see_slide_m: float  # an object sliding this far in the fingers is seen slipping
    preclose: bool  # close the gripper to about the object's size while approaching
    preclose_margin_m: float  # ... leaving this much room
    settle_s: float  # how long they hold still to check a fresh grasp before pulling / lifting
    settle_sd_s: float
    position_tol_m: float  # how close to a waypoint counts as "there"
    pull_speed_mps: float  # upward hand speed while unplugging / detaching
    hesitation_s: float  # pause between the phases (looking, deciding)
    description: str = ""

    def draw(self, rng: np.random.Generator) -> "RunTraits":
        """This run's values of the person's traits."""
        def pos(mean: float, sd: float, lo: float) -> float:
            return max(lo, float(rng.normal(mean, sd)))

        return RunTraits(
            reaction_s=pos(self.reaction_s, self.reaction_sd_s, 0.08),
            hand_speed_mps=min(0.1, pos(self.hand_speed_mps, self.hand_speed_sd * self.hand_speed_mps, 0.02)),
            target_f=min(0.92, pos(self.target_f, self.target_f_sd, 0.3)),
            settle_s=pos(self.settle_s, self.settle_sd_s, 0.1),
            hesitation_s=pos(self.hesitation_s, 0.3 * self.hesitation_s, 0.0),
            extra_squeeze_s=pos(self.extra_squeeze_s, 0.3 * self.extra_squeeze_s, 0.0),
        )


@dataclass(frozen=True)
class RunTraits:
    reaction_s: float
    hand_speed_mps: float
    target_f: float
    settle_s: float
    hesitation_s: float
    extra_squeeze_s: float


PROFILES: dict[str, OperatorProfile] = {
    p.name: p
    for p in (
        # An author of the paper: quick, steady, pre-closes while approaching, a moderate squeeze.
        OperatorProfile("experienced", True, reaction_s=0.25, reaction_sd_s=0.04, hand_gain_per_s=1.3,
                        hand_speed_mps=0.065, hand_speed_sd=0.08, tremor_mps=0.003, target_f=0.55, target_f_sd=0.03,
                        slip_drop=0.25, regrip_extra_f=0.03, regrip_s=0.3, extra_squeeze_s=0.15, see_slide_m=0.006, preclose=True, preclose_margin_m=0.008, settle_s=0.6,
                        settle_sd_s=0.15, position_tol_m=0.006, pull_speed_mps=0.02, hesitation_s=0.8,
                        description="familiar with T2H (an author): quick, steady, moderate squeeze"),
        # Non-experienced user 1 (the paper: PA off): slower, shakier, squeezes harder, notices slips late.
        OperatorProfile("novice_1", False, reaction_s=0.45, reaction_sd_s=0.08, hand_gain_per_s=0.9,
                        hand_speed_mps=0.045, hand_speed_sd=0.15, tremor_mps=0.006, target_f=0.65, target_f_sd=0.05,
                        slip_drop=0.35, regrip_extra_f=0.04, regrip_s=0.5, extra_squeeze_s=0.4, see_slide_m=0.01, preclose=False, preclose_margin_m=0.015, settle_s=1.2,
                        settle_sd_s=0.4, position_tol_m=0.008, pull_speed_mps=0.03, hesitation_s=1.6,
                        description="first time with T2H: slow, shaky, squeezes hard, notices slips late"),
        # Non-experienced user 2 (the paper: PA on): a little quicker than user 1, pre-closes partly.
        OperatorProfile("novice_2", False, reaction_s=0.40, reaction_sd_s=0.07, hand_gain_per_s=1.0,
                        hand_speed_mps=0.05, hand_speed_sd=0.12, tremor_mps=0.005, target_f=0.62, target_f_sd=0.05,
                        slip_drop=0.3, regrip_extra_f=0.04, regrip_s=0.45, extra_squeeze_s=0.3, see_slide_m=0.009, preclose=True, preclose_margin_m=0.02, settle_s=1.0,
                        settle_sd_s=0.3, position_tol_m=0.008, pull_speed_mps=0.03, hesitation_s=1.4,
                        description="first time with T2H: cautious, pre-closes with a wide margin"),
        # A third non-experienced style (not in the paper's protocol; selectable): light-handed and hesitant.
        OperatorProfile("novice_light", False, reaction_s=0.5, reaction_sd_s=0.1, hand_gain_per_s=0.9,
                        hand_speed_mps=0.05, hand_speed_sd=0.15, tremor_mps=0.007, target_f=0.45, target_f_sd=0.05,
                        slip_drop=0.4, regrip_extra_f=0.04, regrip_s=0.4, extra_squeeze_s=0.05, see_slide_m=0.012, preclose=False, preclose_margin_m=0.015, settle_s=1.5,
                        settle_sd_s=0.5, position_tol_m=0.01, pull_speed_mps=0.035, hesitation_s=1.5,
                        description="first time with T2H: squeezes too lightly, hesitant"),
        # The demo's operator (not in the paper's protocol): the experienced operator's hands, but a light
        # grip: they stop closing as soon as the vibration feels firm, with no extra squeeze. Enough to
        # hold the grape, not to pull it off its stem: without PA it slides out of the fingers.
        OperatorProfile("gentle", True, reaction_s=0.2, reaction_sd_s=0.03, hand_gain_per_s=1.3,
                        hand_speed_mps=0.065, hand_speed_sd=0.08, tremor_mps=0.003, target_f=0.46, target_f_sd=0.02,
                        slip_drop=0.25, regrip_extra_f=0.05, regrip_s=0.3, extra_squeeze_s=0.0, see_slide_m=0.01,
                        preclose=True, preclose_margin_m=0.008, settle_s=0.6, settle_sd_s=0.15, position_tol_m=0.006,
                        pull_speed_mps=0.01, hesitation_s=0.8,
                        description="familiar with T2H, quick and steady, but a light grip with no extra squeeze"),
    )
}


def get_profile(name: str) -> OperatorProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown operator profile {name!r}; one of {', '.join(PROFILES)}") from None


# ----------------------------------------------------------------------------------------------
# Task geometry
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskPlan:
    """Where the operator moves the gripper (TCP, base frame, m), derived from the scene."""

    approach_above_m: float = 0.07  # above the object's centre before descending
    grasp_z_min_m: float = 0.005  # the TCP never goes lower (the experiment lowers the commander's workspace floor to the table)
    grasp_z_offset_m: float = 0.0  # TCP height relative to the object's centre when grasping
    carry_z_m: float = 0.11  # carry height (below the obstacle's top: they go around it)
    obstacle_clearance_m: float = 0.07  # from the obstacle's surface to the TCP when passing it
    place_above_floor_m: float = 0.025  # object bottom above the bowl floor when letting go
    retreat_up_m: float = 0.06
    detach_pull_m: float = 0.05  # how far they pull up at most before deciding it is stuck
    release_margin_m: float = 0.015  # open to the object's size + this when letting go

    def grasp_z(self, obj_z: float) -> float:
        return max(self.grasp_z_min_m, obj_z + self.grasp_z_offset_m)

    def carry_waypoints(self, scene: Scene) -> list[Vec3]:
        """Around the obstacle on the robot's side (smaller x), then above the bowl."""
        ox, oy = scene.obstacle.center_xy
        bx, by = scene.bowl.center_xy
        x_pass = ox - scene.obstacle.radius_m - self.obstacle_clearance_m
        return [(x_pass, oy - 0.06, self.carry_z_m), (x_pass, oy + 0.06, self.carry_z_m), (bx, by, self.carry_z_m)]

    def place_z(self, scene: Scene, spec: objects.ObjectSpec, tcp_to_obj_z: float) -> float:
        obj_center = scene.table_z_m + scene.bowl.floor_height_m + self.place_above_floor_m + spec.height_m / 2
        return max(self.grasp_z_min_m, obj_center - tcp_to_obj_z)


# ----------------------------------------------------------------------------------------------
# The brain
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Observation:
    """What the operator perceives at one instant (None: not seen yet)."""

    t: float  # simulated s
    tcp_m: Vec3 | None = None
    gripper_width_m: float | None = None
    robot_mode: str | None = None
    f: float | None = None
    object_m: Vec3 | None = None
    #: Where the TCP was when the object was where ``object_m`` says (both seen at the same instant:
    #: the two streams arrive with different delays, and comparing the newest of each would make a
    #: moving hand look as if the object slid in it).
    tcp_at_object_m: Vec3 | None = None
    #: The robot shows it receives this controller (the commander's state reports the age of the
    #: newest controller sample); unknown counts as yes.
    controls_seen: bool = True


@dataclass(frozen=True)
class Controls:
    linear_mps: Vec3 = (0.0, 0.0, 0.0)
    button_a: bool = False
    button_b: bool = False
    index_trigger: float = 0.0
    grip_trigger: float = 0.0


@dataclass
class Event:
    t: float
    what: str
    detail: str = ""


#: The slowest deliberate hand motion near a goal [m/s] (above the commander's 5 mm/s deadband).
MIN_DELIBERATE_MPS = 0.007
#: The widest the operator waits for when opening (the commander's 'open' goes to 70 mm) [m].
OPEN_LIMIT_M = 0.068
#: How long a change of the vibration must last before a person takes it as real [s].
FEEL_S = 0.25

PHASES = ("wait", "calibrate", "approach", "descend", "close", "settle", "detach", "lift", "carry", "lower",
          "release", "retreat", "recover", "done", "failed")


ZERO: Vec3 = (0.0, 0.0, 0.0)


def _held(v: Vec3 = ZERO, **inputs: float) -> Controls:
    """Controls with the deadman (A) held: the hand moves the robot with ``v``."""
    return Controls(v, True, **inputs)


@dataclass(frozen=True)
class Moment:
    """What a phase handler decides on: now, the step, and the world as perceived (delayed)."""

    t: float  # simulated s
    dt: float  # since the previous step [s]
    since: float  # in the current phase [s]
    tcp: Vec3
    width: float  # gripper opening [m]
    f: float  # vibration amplitude [0, 1]
    obj: Vec3
    tcp_o: Vec3  # the TCP when the object was where ``obj`` says
    controls_seen: bool


@dataclass
class OperatorBrain:
    """The operator's behaviour, stepped with simulated time. Pure: seeded, no I/O."""

    profile: OperatorProfile
    object_name: str
    seed: int = 0
    scene: Scene = field(default_factory=lambda: make_scene("paper"))
    plan: TaskPlan = field(default_factory=TaskPlan)
    calibrate: bool = True
    calibration_wait_s: float = 2.5
    max_duration_s: float = 240.0
    max_attempts: int = 6

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.spec = objects.get(self.object_name)
        self.traits = self.profile.draw(self.rng)
        # What they see of the object's size: a visual estimate, a few percent off.
        self.est_width_m = self.spec.width_m * float(1.0 + self.rng.normal(0.0, 0.04))
        self.phase = "wait"
        self.phase_t = 0.0
        self.events: list[Event] = []
        self._seen: collections.deque[Observation] = collections.deque()
        self._tremor = np.zeros(3)
        self._t0: float | None = None
        self.t_start_motion: float | None = None
        self.attempts = 0
        self.regrips = 0
        self.drops_seen = 0
        self.target_f = self.traits.target_f
        self.f_hold = 0.0
        self.f_peak = 0.0
        self.obj_offset: np.ndarray | None = None  # object - TCP when the grasp was made
        self.waypoints: list[Vec3] = []
        self.resume_phase: str | None = None
        self.pull_start_z: float | None = None
        self.obj_start_z: float | None = None
        self._close_hist: collections.deque[tuple[float, float, float]] = collections.deque()
        self.extra_squeeze_s = self.traits.extra_squeeze_s
        self._reached_t: float | None = None  # when the vibration reached the target in this closing
        self._regrip_from_f = 0.0
        self._low_since: float | None = None
        self._drop_since: float | None = None
        self._last_perceived: Observation | None = None
        self.result = "running"

    # ---- perception ----------------------------------------------------------------------
    def perceive(self, obs: Observation) -> Observation | None:
        """What the operator has taken in by ``obs.t``: the world as it was ``reaction_s`` ago."""
        self._seen.append(obs)
        cutoff = obs.t - self.traits.reaction_s
        latest = None
        while self._seen and self._seen[0].t <= cutoff:
            latest = self._seen.popleft()
        if latest is not None:
            self._last_perceived = latest
        return self._last_perceived

    # ---- helpers ---------------------------------------------------------------------------
    def _go(self, phase: str, t: float, detail: str = "") -> None:
        self.events.append(Event(round(t, 3), phase, detail))
        if phase == "recover" and self.phase != "recover":
            # It got away: next time they squeeze harder and longer.
            self.target_f = min(0.95, self.target_f + self.profile.regrip_extra_f)
            self.extra_squeeze_s += 0.3
        self.phase, self.phase_t = phase, t

    def _start_close(self, t: float, regrip: bool, f_now: float = 0.0) -> None:
        self._close_hist.clear()
        self._low_since = self._drop_since = None
        self._reached_t = None
        self._regrip_from_f = f_now
        if not regrip:
            self.obj_offset = None
        self._go("close", t)

    def _object_slides(self, tcp: Vec3, obj: Vec3) -> bool:
        """Visibly sliding in the fingers (but not yet gone)."""
        if self.obj_offset is None:
            return False
        d = float(np.linalg.norm(np.array(obj) - np.array(tcp) - self.obj_offset))
        return self.profile.see_slide_m < d

    def _hand_towards(self, tcp: Vec3, target: Vec3, dt: float, speed: float | None = None) -> Vec3:
        p = self.profile
        vmax = speed if speed is not None else self.traits.hand_speed_mps
        err = np.array(target) - np.array(tcp)
        v = p.hand_gain_per_s * err
        n = float(np.max(np.abs(v)))
        if n > vmax:
            v *= vmax / n  # a person slows down along the whole motion, not per axis
        # Close to the goal a person still moves deliberately (faster than the commander's 5 mm/s
        # deadband) until they are there, rather than creeping.
        push = np.abs(err) > 0.5 * self._tol()
        slow = np.abs(v) < MIN_DELIBERATE_MPS
        v = np.where(push & slow, np.sign(err) * MIN_DELIBERATE_MPS, v)
        # Tremor: smoothed (first-order) noise, ~0.3 s correlation.
        a = math.exp(-dt / 0.3) if dt > 0 else 1.0
        self._tremor = a * self._tremor + math.sqrt(max(0.0, 1 - a * a)) * self.rng.normal(0.0, p.tremor_mps, 3)
        v = v + self._tremor
        return (float(v[0]), float(v[1]), float(v[2]))

    def _open_width(self, margin_m: float) -> float:
        """How far they open to let go / to get around it: its size plus a margin, as far as the
        gripper goes (its 'open' stops at 7 cm)."""
        return min(self.est_width_m + margin_m, OPEN_LIMIT_M)

    def _tol(self) -> float:
        """How precisely they place the fingers: finer for small objects."""
        return min(self.profile.position_tol_m, 0.2 * self.spec.width_m)

    def _near(self, tcp: Vec3, target: Vec3, tol: float | None = None) -> bool:
        tol = self._tol() if tol is None else tol
        return float(np.max(np.abs(np.array(tcp) - np.array(target)))) <= tol

    def _object_follows(self, tcp: Vec3, obj: Vec3) -> bool:
        if self.obj_offset is None:
            return False
        return float(np.linalg.norm(np.array(obj) - np.array(tcp) - self.obj_offset)) < 0.02

    def _object_dropped(self, tcp: Vec3, obj: Vec3) -> bool:
        """Visibly no longer in the fingers: well below where it was held."""
        if self.obj_offset is None:
            return False
        d = np.array(obj) - np.array(tcp) - self.obj_offset
        return float(np.linalg.norm(d)) > 0.04

    def _in_bowl(self, obj: Vec3) -> bool:
        return self.scene.bowl.contains(obj[0], obj[1]) and obj[2] < self.scene.bowl.rim_height_m + 0.02

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "failed")

    # ---- one step --------------------------------------------------------------------------
    def step(self, obs: Observation, dt: float) -> Controls:
        """Decide the controls at ``obs.t`` (simulated s) from what was perceived by then.

        The phase's rule (:data:`PHASE_RULES`) says whether the deadman is held in it, whether
        they look before acting, and whether the object is supposed to be in the fingers (then
        they first check it is still there and not slipping); its handler decides the rest."""
        t = obs.t
        if self._t0 is None:
            self._t0 = t
        seen = self.perceive(obs)
        if self.finished:
            return Controls()
        if t - self._t0 > self.max_duration_s:
            self.result = "timeout"
            self._go("failed", t, "ran out of time")
            return Controls()
        if seen is None or seen.tcp_m is None or seen.f is None or seen.object_m is None \
                or seen.gripper_width_m is None:
            return Controls()  # waiting until everything is in view
        m = Moment(t=t, dt=dt, since=t - self.phase_t, tcp=seen.tcp_m, width=seen.gripper_width_m, f=seen.f,
                   obj=seen.object_m, tcp_o=seen.tcp_at_object_m or seen.tcp_m, controls_seen=seen.controls_seen)
        rule = PHASE_RULES[self.phase]
        if rule.deadman and self.t_start_motion is None:
            self.t_start_motion = t
        if rule.looks_first and m.since < 0.5 * self.traits.hesitation_s:
            return _held()  # looking where to go next
        if rule.holding:
            c = self._check_hold(m)
            if c is not None:
                return c
        return rule.handler(self, m)

    # ---- the phases (one handler each; PHASE_RULES below maps phase -> handler) -----------
    def _on_wait(self, m: Moment) -> Controls:
        # B only once the robot shows it receives this controller (its state reports the age of the
        # newest controller sample): the commander ignores a button it first sees held, so a press
        # sent before it has our stream would be lost.
        if m.controls_seen:
            self._go("calibrate" if self.calibrate else "approach", m.t)
        return Controls()

    def _on_calibrate(self, m: Moment) -> Controls:
        # B, briefly, with nothing touching the gels; then wait for the calibration to finish.
        if m.since < 0.25:
            return Controls(button_b=True)
        if m.since < 0.25 + self.calibration_wait_s:
            return Controls()
        self._go("approach", m.t, "calibrated")
        return Controls()

    def _on_approach(self, m: Moment) -> Controls:
        plan, obj, width = self.plan, m.obj, m.width
        target = (obj[0], obj[1], max(plan.grasp_z(obj[2]) + plan.approach_above_m, obj[2] + 0.05))
        v = self._hand_towards(m.tcp, target, m.dt)
        trig = 0.0
        if self.profile.preclose and width > self.est_width_m + self.profile.preclose_margin_m:
            trig = 1.0
        grip = 1.0 if width < self.est_width_m + 0.004 else 0.0  # too narrow to go around it: open
        if self._near(m.tcp, target, 2 * self.profile.position_tol_m) and trig == 0.0 and grip == 0.0:
            self.attempts += 1
            self._go("descend", m.t, f"attempt {self.attempts}")
        return _held(v, index_trigger=trig if not grip else 0.0, grip_trigger=grip)

    def _on_descend(self, m: Moment) -> Controls:
        target = (m.obj[0], m.obj[1], self.plan.grasp_z(m.obj[2]))
        v = self._hand_towards(m.tcp, target, m.dt, speed=min(self.traits.hand_speed_mps, 0.05))
        if self._near(m.tcp, target):
            self.obj_start_z = m.obj[2]
            self._start_close(m.t, regrip=False)
            return _held()
        return _held(v)

    def _on_close(self, m: Moment) -> Controls:
        # Hold the back trigger until the vibration reaches their target, and a little longer
        # (how hard they squeeze); they perceive f late, so they also overshoot by v_g x delay.
        # A regrip after a felt slip: squeeze until f has clearly grown, and for a while.
        t, f, width, since = m.t, m.f, m.width, m.since
        self._close_hist.append((t, f, width))
        while self._close_hist and self._close_hist[0][0] < t - 1.5:
            self._close_hist.popleft()
        if since < self.traits.hesitation_s * 0.5 and self.resume_phase is None:
            return _held()
        stalled = (len(self._close_hist) > 5 and since > 2.0
                   and abs(self._close_hist[0][2] - width) < 0.0003)
        if self.resume_phase is None:
            reached = f >= self.target_f
            hold_on = self.extra_squeeze_s
        else:
            reached = f >= min(0.97, self._regrip_from_f + self.profile.regrip_extra_f) and since >= self.profile.regrip_s
            hold_on = 0.0
        if reached and self._reached_t is None:
            self._reached_t = t
        if stalled or (self._reached_t is not None and t - self._reached_t >= hold_on):
            self.f_hold = f
            self.f_peak = f
            self._go("settle", t, f"f={f:.2f} target={self.target_f:.2f}{' stalled' if stalled else ''}")
            return _held()
        if width < 0.002:
            self._go("recover", t, "closed on nothing")
            return _held(grip_trigger=1.0)
        return _held(index_trigger=1.0)

    def _on_settle(self, m: Moment) -> Controls:
        t, f, obj, tcp = m.t, m.f, m.obj, m.tcp
        self.f_peak = max(self.f_peak, f)
        if m.since >= (self.traits.settle_s if self.resume_phase is None else 0.5 * self.traits.settle_s):
            self.f_hold = max(self.f_hold, f)
            if f < 0.12:
                self._go("recover", t, "nothing felt")
                return _held()
            if self.obj_offset is None:
                # Where the object sits in the fingers, as they see it now.
                self.obj_offset = np.array(obj) - np.array(m.tcp_o)
            if self.spec.attached_at_start and self.resume_phase is None and self.obj_start_z is not None \
                    and abs(obj[2] - self.obj_start_z) < 0.01:
                self.pull_start_z = tcp[2]
                self._go("detach", t)
            elif self.resume_phase is not None:
                nxt, self.resume_phase = self.resume_phase, None
                self.obj_offset = np.array(obj) - np.array(m.tcp_o)
                self._go(nxt, t, "resumed after regrip")
            else:
                self._go("lift", t)
        return _held()

    def _check_hold(self, m: Moment) -> Controls | None:
        """The object is (supposed to be) in the fingers: watch the vibration and the object.
        Controls if it is gone or slipping (the phase changes), None to carry on with the phase."""
        t, f, obj, tcp_o, ph = m.t, m.f, m.obj, m.tcp_o, self.phase
        self.f_peak = max(self.f_peak, f)
        # A person integrates the vibration over a few hundred ms: a blip is not a change.
        self._low_since = (self._low_since if self._low_since is not None else t) if f < 0.12 else None
        self._drop_since = ((self._drop_since if self._drop_since is not None else t)
                            if f < self.f_hold * (1.0 - self.profile.slip_drop) else None)
        gone = self.f_hold > 0.2 and self._low_since is not None and t - self._low_since >= FEEL_S
        if gone or (self._object_dropped(tcp_o, obj) and not (
                ph == "detach" and abs(obj[2] - (self.obj_start_z or obj[2])) < 0.005)):
            if self._in_bowl(obj) and ph == "lower":
                self._go("release", t, "it fell into the bowl")
            else:
                self.drops_seen += 1
                self._go("recover", t, "felt it go" if gone else "saw it drop")
            return _held()
        felt = self.f_hold > 0.2 and self._drop_since is not None and t - self._drop_since >= 0.5 * FEEL_S
        seen = self._object_slides(tcp_o, obj)
        if felt or seen:
            # It is slipping: stop and squeeze harder.
            self.regrips += 1
            self.resume_phase = ph
            self._start_close(t, regrip=True, f_now=f)
            self.events[-1].detail = (f"felt a slip (f {self.f_hold:.2f} -> {f:.2f})" if felt
                                      else "saw it slide in the fingers")
            return _held()
        return None

    def _on_detach(self, m: Moment) -> Controls:
        # Pull up slowly; it is off when the object visibly comes along.
        tcp, obj, plan = m.tcp, m.obj, self.plan
        target = (tcp[0], tcp[1], (self.pull_start_z or tcp[2]) + plan.detach_pull_m)
        v = self._hand_towards(tcp, target, m.dt, speed=self.profile.pull_speed_mps)
        if self.obj_start_z is not None and obj[2] - self.obj_start_z > 0.012 and self._object_follows(m.tcp_o, obj):
            self._go("lift", m.t, "came off")
        elif tcp[2] - (self.pull_start_z or tcp[2]) > plan.detach_pull_m - 0.005:
            # Fingers went up, the object stayed: they slid off. Open and try again.
            self.drops_seen += 1
            self._go("recover", m.t, "pulled off without it")
        return _held(v)

    def _on_lift(self, m: Moment) -> Controls:
        tcp, plan = m.tcp, self.plan
        v = self._hand_towards(tcp, (tcp[0], tcp[1], plan.carry_z_m), m.dt)
        v = (0.0, 0.0, v[2])
        if tcp[2] >= plan.carry_z_m - self.profile.position_tol_m:
            self.waypoints = plan.carry_waypoints(self.scene)
            self._go("carry", m.t)
        return _held(v)

    def _on_carry(self, m: Moment) -> Controls:
        if not self.waypoints:
            self.waypoints = self.plan.carry_waypoints(self.scene)
        wp = self.waypoints[0]
        last = len(self.waypoints) == 1
        v = self._hand_towards(m.tcp, wp, m.dt)
        if self._near(m.tcp, wp, self.profile.position_tol_m if last else 3 * self.profile.position_tol_m):
            self.waypoints.pop(0)
            if not self.waypoints:
                self._go("lower", m.t)
        return _held(v)

    def _on_lower(self, m: Moment) -> Controls:
        off_z = float(self.obj_offset[2]) if self.obj_offset is not None else 0.0
        bx, by = self.scene.bowl.center_xy
        target = (bx, by, self.plan.place_z(self.scene, self.spec, off_z))
        v = self._hand_towards(m.tcp, target, m.dt, speed=min(self.traits.hand_speed_mps, 0.05))
        if self._near(m.tcp, target):
            self._go("release", m.t)
            return _held()
        return _held(v)

    def _on_release(self, m: Moment) -> Controls:
        if m.width < self._open_width(self.plan.release_margin_m):
            return _held(grip_trigger=1.0)
        if m.since > self.traits.hesitation_s * 0.5:
            self._go("retreat", m.t)
        return _held()

    def _on_retreat(self, m: Moment) -> Controls:
        tcp = m.tcp
        target = (tcp[0], tcp[1], self.scene.bowl.rim_height_m + self.plan.retreat_up_m)
        v = self._hand_towards(tcp, target, m.dt)
        if tcp[2] >= target[2] - 2 * self.profile.position_tol_m:
            if self._in_bowl(m.obj):
                self.result = "placed"
                self._go("done", m.t, "in the bowl")
                return Controls()
            self.drops_seen += 1
            self._go("recover", m.t, "not in the bowl")
        return _held(v)

    def _on_recover(self, m: Moment) -> Controls:
        # Open, go up a little, look where it is, and start again.
        self.obj_offset = None
        self.resume_phase = None
        if self.attempts >= self.max_attempts:
            self.result = "gave_up"
            self._go("failed", m.t, f"{self.attempts} attempts")
            return Controls()
        tcp = m.tcp
        open_enough = m.width >= self._open_width(0.015)
        target = (tcp[0], tcp[1], max(tcp[2], self.plan.grasp_z(m.obj[2]) + 0.03))
        v = self._hand_towards(tcp, target, m.dt) if open_enough else (0.0, 0.0, 0.0)
        if open_enough and m.since > self.traits.hesitation_s:
            self._go("approach", m.t, "again")
        return _held(v, grip_trigger=0.0 if open_enough else 1.0)

    def _on_finished(self, m: Moment) -> Controls:
        return Controls()  # done or failed: hands off (step() returns before this; kept for the table)

    def summary(self) -> dict:
        return {
            "profile": self.profile.name,
            "object": self.object_name,
            "seed": self.seed,
            "result": self.result,
            "traits": dataclasses.asdict(self.traits),
            "est_width_m": round(self.est_width_m, 5),
            "attempts": self.attempts,
            "regrips": self.regrips,
            "drops_seen": self.drops_seen,
            "final_target_f": round(self.target_f, 3),
            "t_start_motion": self.t_start_motion,
            "events": [dataclasses.asdict(e) for e in self.events],
        }



@dataclass(frozen=True)
class PhaseRule:
    """How one phase is handled: its handler, and what :meth:`OperatorBrain.step` does before it."""

    handler: Callable[[OperatorBrain, Moment], Controls]
    #: The deadman (A) is held from this phase on (the task's motion has started).
    deadman: bool = True
    #: They look for half their hesitation time before acting (the hand held still).
    looks_first: bool = False
    #: The object is supposed to be in the fingers: first check it is still there and not slipping.
    holding: bool = False


B = OperatorBrain
#: One rule per phase of :data:`PHASES` (tests/test_operators.py checks the table covers them).
PHASE_RULES: dict[str, PhaseRule] = {
    "wait": PhaseRule(B._on_wait, deadman=False),
    "calibrate": PhaseRule(B._on_calibrate, deadman=False),
    "approach": PhaseRule(B._on_approach, looks_first=True),
    "descend": PhaseRule(B._on_descend),
    "close": PhaseRule(B._on_close),
    "settle": PhaseRule(B._on_settle),
    "detach": PhaseRule(B._on_detach, holding=True),
    "lift": PhaseRule(B._on_lift, looks_first=True, holding=True),
    "carry": PhaseRule(B._on_carry, holding=True),
    "lower": PhaseRule(B._on_lower, looks_first=True, holding=True),
    "release": PhaseRule(B._on_release),
    "retreat": PhaseRule(B._on_retreat),
    "recover": PhaseRule(B._on_recover),
    "done": PhaseRule(B._on_finished, deadman=False),
    "failed": PhaseRule(B._on_finished, deadman=False),
}
del B


# ----------------------------------------------------------------------------------------------
# Around the brain: what the process needs decided, without Zenoh
# ----------------------------------------------------------------------------------------------
class TcpHistory:
    """Recent TCP positions by robot-state stamp, to see the hand where it was when the object was seen."""

    def __init__(self, maxlen: int = 256):
        self._h: collections.deque[tuple[int, Vec3]] = collections.deque(maxlen=maxlen)

    def add(self, stamp_ns: int, position_m: Vec3) -> None:
        """Record a robot state (an older or repeated stamp is ignored)."""
        if not self._h or self._h[-1][0] < stamp_ns:
            self._h.append((stamp_ns, position_m))

    def at(self, stamp_ns: int) -> Vec3 | None:
        """The TCP position at ``stamp_ns`` (linear interpolation; clamped to the ends; None: empty)."""
        h = self._h
        if not h:
            return None
        if stamp_ns <= h[0][0]:
            return h[0][1]
        prev = h[0]
        for cur in h:
            if cur[0] >= stamp_ns:
                span = cur[0] - prev[0]
                u = (stamp_ns - prev[0]) / span if span > 0 else 1.0
                return tuple(a + u * (b - a) for a, b in zip(prev[1], cur[1]))  # type: ignore[return-value]
            prev = cur
        return h[-1][1]


class DeadmanRearm:
    """A held deadman the robot does not answer does nothing until released.

    The commander disarms held controls after a watchdog stop or at start-up; like a person who
    sees the robot not responding, the operator lets go of everything briefly and presses again."""

    #: Held this long [s] with the robot not in teleop ...
    UNANSWERED_S = 0.5
    #: ... they let go for this long [s].
    RELEASE_S = 0.15

    def __init__(self) -> None:
        self._until = -1.0
        self._since: float | None = None

    def filter(self, c: Controls, t: float, robot_mode: str | None) -> Controls:
        """The controls to send at ``t`` (simulated s) given the robot's current mode."""
        if c.button_a and robot_mode not in (None, "teleop"):
            self._since = t if self._since is None else self._since
            if t - self._since > self.UNANSWERED_S:
                self._until, self._since = t + self.RELEASE_S, None
        else:
            self._since = None
        return Controls() if t < self._until else c
