"""The commander's control cycle as pure code: no Zenoh, no hardware, no clock of its own.

:class:`CommanderCore` composes the teleoperation mapping (:mod:`.mapping`) and the arbiter
(:mod:`.arbitration`). The service hands it every input as it is taken from the bus, each with its
arrival time, then asks it to decide one cycle, and applies the decision to the backend:

- :meth:`CommanderCore.controller`: one controller sample (oldest first). A sample whose
  acquisition stamp is older than ``max_command_stamp_age_ms`` (when that is on) is dropped and
  counts as missing; a sample from another source than the last (another app, a reconnected one)
  resets the mapping, so whatever it holds must be released and pressed again; the rest goes
  through the mapping, whose events (B: calibrate, the toggle button) are returned to the service.
- :meth:`CommanderCore.world`: the simulated world's grip force on the object.
- :meth:`CommanderCore.estop`: engage (latched) or reset the E-stop.
- :meth:`CommanderCore.cycle`: the watchdog (no accepted sample of the driving hand for
  ``watchdog_timeout_ms`` or longer: zero twist, the gripper stops where it is, mode ``watchdog``,
  held controls re-armed), the arbiter's decision with the autonomy's tighten requests, and the
  world's grip force for the backend: a fresh one (at most ``object_max_age_ms`` old) is passed
  on, a late one keeps the last value (a short gap must not end the grasp and start a new grasp
  id, which resets the autonomy), and none for longer than ``object_lost_ms`` means no world.

:func:`apply` hands a cycle's decision to a backend through its interface (:mod:`.backends`), so the
whole cycle runs without Zenoh against the kinematic backend in the tests.

Times are one monotonic clock in integer nanoseconds (simulated time), passed explicitly, so the
paper's bounds hold exactly on a test's fake clock; ``stamp_now_ns`` is the header-stamp clock.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

from t2h.schemas.messages import ControllerState, GraspTighten
from t2h.schemas.types import ZERO3

from .arbitration import Arbiter, Decision, Measured, Mode
from .backends import Backend, BackendState
from .config import CommanderConfig
from .mapping import TeleopCommand, TeleopMapping

#: A source of controller samples: (header.source, app, session).
Source = tuple[str, str, int]


def ms_to_ns(ms: float) -> int:
    """Milliseconds (a config value) -> integer nanoseconds."""
    return int(round(ms * 1e6))


def measured_of(state: BackendState) -> Measured:
    """The arbiter's view of what a backend reports."""
    return Measured(state.position_m, state.gripper_width_m, state.grasped, state.error)


def apply(c: Cycle, backend: Backend, dt_s: float) -> BackendState:
    """Hand one cycle's decision to the backend (through its interface), advance it by ``dt_s``
    simulated seconds and return what it then reports."""
    d = c.decision
    if c.update_grip_force:
        backend.observe_object(c.grip_force_n)
    backend.command_twist(d.linear_mps, d.angular_radps)
    a = d.gripper_action
    if a is not None:
        if a.kind == "stop":
            backend.gripper_stop()
        else:
            backend.gripper_move(a.width_m, a.speed_mps)
    backend.step(dt_s)
    return backend.read()


def integration_step_s(elapsed_s: float, control_rate_hz: float) -> float:
    """The time one cycle integrates [s]: what passed since the last cycle, but after a stall (a
    loaded machine) at most 0.1 s (or 5 periods), as long as a real arm's last velocity motion would
    have kept it moving, no longer."""
    return min(elapsed_s, max(5.0 / control_rate_hz, 0.1))


def publish_every(control_rate_hz: float, state_rate_hz: float) -> int:
    """Publish the state every this many control cycles."""
    return max(1, int(control_rate_hz // state_rate_hz))


@dataclass(frozen=True)
class SampleResult:
    """What one controller sample did."""

    accepted: bool
    events: tuple[str, ...] = ()  # the mapping's: "calibrate", "toggle_autonomy", "deadman_released"
    source_change: tuple[Source, Source] | None = None  # (previous, new) when another source took the hand
    command: bool = False  # it produced a command of the driving hand


@dataclass(frozen=True)
class Cycle:
    """One cycle's decision, and the world's grip force for the backend when it changes."""

    decision: Decision
    update_grip_force: bool = False  # False: leave the backend's last value as it is
    grip_force_n: float | None = None  # None: no world (the fingers alone decide the grasp flag)


class CommanderCore:
    """The commander's decisions, one control cycle at a time. Not thread-safe: one loop."""

    def __init__(self, cfg: CommanderConfig | None = None, follow_world: bool | None = None):
        cfg = cfg or CommanderConfig()
        self.cfg = cfg
        self.hand = cfg.mapping.hand
        hands = {self.hand}
        if cfg.mapping.toggle_binding is not None:
            hands.add(cfg.mapping.toggle_binding[0])
        #: The hands to read: the driving one, and the one of the autonomy-toggle button.
        self.hands: tuple[str, ...] = tuple(sorted(hands))
        self.mapping = TeleopMapping(cfg.mapping)
        self.arbiter = Arbiter(cfg.safety, cfg.gripper, control_period_s=1.0 / cfg.control_rate_hz)
        self.watchdog_ns = ms_to_ns(cfg.safety.watchdog_timeout_ms)
        self.max_stamp_age_ns = ms_to_ns(cfg.safety.max_command_stamp_age_ms)  # 0 = off
        if follow_world is None:
            follow_world = cfg.follow_world and cfg.backend_class.follows_world
        self.follow_world = follow_world
        self.object_max_age_ns = ms_to_ns(cfg.object_max_age_ms)
        self.object_lost_ns = ms_to_ns(cfg.object_lost_ms)
        self.decision = Decision()
        self.mode: Mode = "idle"
        self.message = "E-stop latched at start (estop_on_start): reset it to move" if cfg.safety.estop_on_start else ""
        self.counts = {"source_changes": 0, "old_samples_dropped": 0}
        self._received_ns: dict[str, int] = {}  # hand -> arrival of its last sample
        self._accepted_ns: dict[str, int] = {}  # hand -> arrival of its last accepted sample
        self._sources: dict[str, Source] = {}
        self._command: TeleopCommand | None = None  # the newest mapped command of this cycle
        self._gripper_changed = False
        self._world: tuple[float, int] | None = None  # (grip force [N], arrival)

    # ---- inputs -----------------------------------------------------------------------------
    def controller(self, hand: str, msg: ControllerState, received_ns: int, stamp_now_ns: int) -> SampleResult:
        """One controller sample read from ``hand``'s key (arrived at ``received_ns``)."""
        self._received_ns[hand] = received_ns
        if self.max_stamp_age_ns > 0 and stamp_now_ns - msg.header.stamp_ns > self.max_stamp_age_ns:
            self.counts["old_samples_dropped"] += 1
            return SampleResult(accepted=False)
        self._accepted_ns[hand] = received_ns
        ident: Source = (msg.header.source, msg.app, msg.session)
        prev = self._sources.get(hand)
        self._sources[hand] = ident
        change = None
        if prev is not None and prev != ident:
            # Another app (or a reconnected one) took over this hand: whatever it holds must be
            # pressed again before it moves the robot, as after a watchdog stop.
            self.mapping.reset(require_release=True)
            self.counts["source_changes"] += 1
            change = (prev, ident)
        out = self.mapping.step(msg)
        if out.command is not None:
            self._command = out.command
            self._gripper_changed = self._gripper_changed or out.command.gripper_changed
        return SampleResult(True, out.events, change, out.command is not None)

    def world(self, grip_force_n: float, received_ns: int) -> None:
        """The simulated world's grip force on its object [N] (arrived at ``received_ns``)."""
        self._world = (grip_force_n, received_ns)

    def estop(self, engage: bool, reason: str) -> bool:
        """Engage (latch) or reset the E-stop; True if that changed it (engaged: halt the backend now)."""
        if engage:
            return self.arbiter.engage_estop(reason)
        if self.arbiter.reset_estop():
            # Held controls must be released first: a reset must not start a motion by itself.
            self.mapping.reset(require_release=True)
            return True
        return False

    # ---- the cycle ----------------------------------------------------------------------------
    def fresh(self, now_ns: int) -> bool:
        """The driving hand's last accepted sample is younger than the watchdog timeout."""
        at = self._accepted_ns.get(self.hand)
        return at is not None and now_ns - at < self.watchdog_ns

    def cycle(self, now_ns: int, measured: Measured, tightens: Iterable[GraspTighten] = ()) -> Cycle:
        """Decide this cycle from what came in since the last one and the robot's measured state."""
        command = self._take_command()
        d = self.arbiter.step(command, self.fresh(now_ns), measured, list(tightens))
        if "watchdog_tripped" in d.events:
            self.mapping.reset(require_release=self.cfg.safety.rearm_after_watchdog)
        self.decision = d
        self.mode = d.mode
        if self.arbiter.last_message:
            self.message = self.arbiter.last_message
        update, force = self._grip_force(now_ns)
        return Cycle(d, update, force)

    def _take_command(self) -> TeleopCommand | None:
        command, changed = self._command, self._gripper_changed
        self._command, self._gripper_changed = None, False
        if command is not None and changed != command.gripper_changed:
            # A press and a release inside one cycle still count as a change (the net intent is sent).
            command = dataclasses.replace(command, gripper_changed=changed)
        return command

    def _grip_force(self, now_ns: int) -> tuple[bool, float | None]:
        if not self.follow_world:
            return False, None
        if self._world is None:
            return True, None
        force, at = self._world
        age = now_ns - at
        if age <= self.object_max_age_ns:
            return True, force
        if age > self.object_lost_ns:
            return True, None  # no world any more: the fingers alone decide the grasp flag
        return False, None  # the world is late (a loaded machine, a network hiccup): keep its last value

    def stopped(self) -> None:
        """The arm was brought to rest on shutdown: the final state says ``stopped``."""
        self.decision = Decision(mode="stopped", gripper=self.decision.gripper)
        self.mode = "stopped"

    # ---- what the service publishes -----------------------------------------------------------
    def received_age_ns(self, now_ns: int) -> int | None:
        """Age of the driving hand's last sample, accepted or not (``RobotState.last_command_age_ms``)."""
        at = self._received_ns.get(self.hand)
        return None if at is None else now_ns - at

    def mode_now(self) -> Mode:
        """The mode to report now: an E-stop request answered between two cycles already shows."""
        if self.arbiter.estop:
            return "estop"
        if self.mode == "estop":
            return "idle"
        return self.mode

    def command_fields(self, stopped: bool = False) -> dict:
        """``OperatorCommand`` fields (all but the header): the command actually applied."""
        d = self.decision
        return {
            "linear_mps": ZERO3 if stopped else d.linear_mps,
            "angular_radps": ZERO3 if stopped else d.angular_radps,
            "deadman": d.deadman and not stopped,
            "gripper": "stop" if stopped and d.gripper != "none" else d.gripper,
            "gripper_speed_mps": 0.0 if stopped else min(d.gripper_speed_mps, 0.2),
        }

    def flags(self, backend_error: str = "") -> list[str]:
        flags = []
        if self.arbiter.estop:
            flags.append("estop")
        if self.mode == "watchdog":
            flags.append("watchdog")
        if backend_error:
            flags.append("backend_error")
        if self.decision.workspace_limited:
            flags.append("workspace_limited")
        return flags

    def counters(self) -> dict[str, int]:
        return {**self.counts, **self.arbiter.counts}
