"""Physics of the simulated world: one object, two gel-covered fingers, a table, a bowl.

Pure (no Zenoh, no clock): :class:`World` is advanced by :meth:`World.step` with the fingers'
pose at the end of the step, their acceleration and the step length in simulated seconds.

The model, briefly (docs/world.md has the full description):

- **Grip force.** Each gel and the object are springs in series: the squeeze
  ``s = width_obj - gripper_width`` (gripper width = distance between the undeformed gel surfaces)
  is shared by the object's own compression and the two gels' indentations, and the same force
  ``F`` acts through all three: ``s = c_obj(F) + 2 d_gel(F)``, solved for ``F``. The gel is a
  Hertz contact (``F = gel_k * sqrt(r / 10 mm) * (d / 1 mm)^1.5``) that bottoms out beyond
  ``gel_max_depth_m``. The gel indentation ``d_gel`` is what the ``sim`` sensor draws.
- **Hold / slip / drop.** The two fingers can transmit a tangential force up to
  ``capacity = 2 mu F``. Held and not sliding, the object moves with the fingers; the friction
  needed for that is ``m a_fingers - (gravity + support + attachment)`` (tangential part). If it
  exceeds the capacity the object slides in the fingers (kinetic friction = capacity, opposing
  the relative motion), its offset on the gels changes (the imprint shift) and ``slip_m`` grows;
  it sticks again when the relative motion stops with the need back under the capacity. Sliding
  more than the object's ``slip_limit_m`` from where it was gripped loses it: a drop.
- **Damage.** A grip force above ``fragility_n`` is recorded (``damaged``, ``max_force_n``).
- **Attachment.** The AUX plug, the grape and the tomato start attached: a spring to their anchor
  (stiffness ``detach_n / detach_travel_m``, damped) with the support of the port / bunch / truss
  below; it lets go when stretched beyond ``detach_travel_m``, i.e. at ``detach_n`` of pull on top
  of the weight. An attached object that is not gripped sits at its anchor.
- **Free object.** Released (the fingers open) or dropped, it falls under gravity and comes to rest
  on the table or, if it lands within the bowl, on the bowl's floor (``in_bowl``).
- **Obstacle.** The hand or the object touching the mustard bottle is counted
  (``events.obstacle_hits``, ``hitting_obstacle``); with ``obstacle="knock"`` a held object is
  knocked out of the fingers (a drop).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace

from t2h.schemas.types import Quat, Vec3

from .objects import REF_COMPRESSION_M, ObjectSpec
from .scene import Scene

GRAVITY = 9.81


# ---- small vector helpers (plain floats: cheaper than numpy for 3-vectors) ----------------------
def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _mul(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a: Vec3) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate ``v`` by the unit quaternion ``q`` (x, y, z, w)."""
    x, y, z, w = q
    # t = 2 q_vec x v ; v' = v + w t + q_vec x t
    tx = 2 * (y * v[2] - z * v[1])
    ty = 2 * (z * v[0] - x * v[2])
    tz = 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + (y * tz - z * ty),
            v[1] + w * ty + (z * tx - x * tz),
            v[2] + w * tz + (x * ty - y * tx))


def rotate_inv(q: Quat, v: Vec3) -> Vec3:
    return rotate((-q[0], -q[1], -q[2], q[3]), v)


def _unit_quat(q: Quat) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    if not n > 0 or not math.isfinite(n):
        return (0.0, 0.0, 0.0, 1.0)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# ---- parameters -----------------------------------------------------------------------------
@dataclass(frozen=True)
class PhysicsParams:
    """Constants of the finger/gel model (the objects' own constants are in :mod:`.objects`)."""

    gravity: float = GRAVITY
    #: Gel force at 1 mm indentation by a 10 mm-radius sphere [N] (Hertz, scaled by sqrt(r/10 mm)).
    gel_k_n: float = 4.0
    gel_ref_radius_m: float = 0.01
    #: Beyond this indentation the gel bottoms out on its rigid backing [m].
    gel_max_depth_m: float = 0.0025
    gel_hard_n_per_m: float = 200000.0
    #: Beyond this compression (fraction of its width) an object is squashed solid [-] ...
    max_object_strain: float = 0.6
    #: ... and this stiff [N/m] (the hand then stalls at its force limit instead of closing through it).
    solid_n_per_m: float = 500000.0
    #: Half-size of the gel pads: an object whose centre lies within it (gripper x, z) is between them [m].
    pad_half_x_m: float = 0.009
    pad_half_z_m: float = 0.012
    #: Integration sub-step [s] (the stiffest spring is the AUX plug's: ~3 kN/m on 15 g).
    substep_s: float = 0.0005
    #: Damping ratio of the attachment spring (stem / plug).
    attach_damping_ratio: float = 0.5
    #: Relative speed below which a sliding object can stick again [m/s].
    stick_speed_mps: float = 2e-4
    #: What touching the obstacle does: "count" (counted and flagged only), "knock" (a held object
    #: is knocked out of the fingers: a drop), "off" (not checked).
    obstacle: str = "count"
    #: The hand around the TCP, for obstacle checks: radius beyond the fingers' half-width, height above the TCP [m].
    hand_margin_m: float = 0.01
    hand_height_m: float = 0.1


@dataclass(frozen=True)
class Fingers:
    """The gripper as the world sees it: TCP (centre between the pads), orientation, width.

    Gripper frame: y is the closing axis (the two gels face each other along it), z points along
    the fingers towards their tips, x across the fingers.
    """

    position_m: Vec3
    orientation_xyzw: Quat = (1.0, 0.0, 0.0, 0.0)
    linear_mps: Vec3 = (0.0, 0.0, 0.0)
    accel_mps2: Vec3 = (0.0, 0.0, 0.0)
    width_m: float = 0.08
    width_speed_mps: float = 0.0


@dataclass(frozen=True)
class Contact:
    """What the object presses onto one gel (the fields of :class:`schemas.messages.SimContact`)."""

    depth_m: float = 0.0
    radius_m: float = 0.01
    shape: str = "sphere"
    shift_m: tuple[float, float] = (0.0, 0.0)


@dataclass
class ObjectStatus:
    """The object's state after a step (the fields of :class:`schemas.messages.ObjectState`)."""

    position_m: Vec3
    held: bool = False
    slipping: bool = False
    dropped: bool = False
    attached: bool = False
    damaged: bool = False
    in_bowl: bool = False
    grip_force_n: float = 0.0
    max_force_n: float = 0.0
    slip_m: float = 0.0


@dataclass
class Events:
    """Counts since the start (for health counters and tests)."""

    grasps: int = 0
    slip_onsets: int = 0
    drops: int = 0
    releases: int = 0
    detached: int = 0
    damage: int = 0
    landings: int = 0
    obstacle_hits: int = 0


def vary(spec: ObjectSpec, variation: float, seed: int) -> ObjectSpec:
    """A seeded variant of ``spec``: width, stiffness, mass and friction each scaled by 1 +- variation."""
    if variation <= 0:
        return spec
    rng = random.Random(seed)
    f = lambda: 1.0 + rng.uniform(-variation, variation)  # noqa: E731
    return replace(spec, width_m=spec.width_m * f(), stiffness_n_per_m=spec.stiffness_n_per_m * f(),
                   mass_kg=spec.mass_kg * f(), friction=spec.friction * f())


class GripModel:
    """Gel + object springs in series: squeeze -> force, gel indentation."""

    def __init__(self, spec: ObjectSpec, params: PhysicsParams):
        self.spec = spec
        self.p = params
        self.gel_k = params.gel_k_n * math.sqrt(spec.radius_m / params.gel_ref_radius_m)
        self.gel_f_max = self.gel_force(params.gel_max_depth_m)

    def gel_force(self, d: float) -> float:
        if d <= 0:
            return 0.0
        dm = self.p.gel_max_depth_m
        if d <= dm:
            return self.gel_k * (d / REF_COMPRESSION_M) ** 1.5
        return self.gel_k * (dm / REF_COMPRESSION_M) ** 1.5 + self.p.gel_hard_n_per_m * (d - dm)

    def gel_depth(self, force: float) -> float:
        """Indentation of one gel under ``force``."""
        if force <= 0:
            return 0.0
        if force <= self.gel_f_max:
            return REF_COMPRESSION_M * (force / self.gel_k) ** (2.0 / 3.0)
        return self.p.gel_max_depth_m + (force - self.gel_f_max) / self.p.gel_hard_n_per_m

    def object_compression(self, force: float) -> float:
        """The object's own compression; beyond ``max_object_strain`` of its width it is solid."""
        s = self.spec
        c_max = self.p.max_object_strain * s.width_m
        f_max = s.force_n(c_max)
        if force <= f_max:
            return s.compression_m(force)
        return c_max + (force - f_max) / self.p.solid_n_per_m

    def squeeze(self, force: float) -> float:
        return self.object_compression(force) + 2.0 * self.gel_depth(force)

    def force(self, squeeze_m: float) -> float:
        """The grip force for a squeeze (object width minus gripper width) [N]."""
        if squeeze_m <= 0:
            return 0.0
        lo, hi = 0.0, 1.0
        while self.squeeze(hi) < squeeze_m:
            lo, hi = hi, hi * 2.0
            if hi > 1e7:
                return hi
        for _ in range(48):
            mid = 0.5 * (lo + hi)
            if self.squeeze(mid) < squeeze_m:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


class World:
    """One object in the scene, advanced step by step with the fingers' state."""

    def __init__(self, spec: ObjectSpec, scene: Scene, params: PhysicsParams | None = None,
                 start_position_m: Vec3 | None = None):
        self.spec = spec
        self.scene = scene
        self.p = params or PhysicsParams()
        self.grip = GripModel(spec, self.p)
        self.anchor: Vec3 = scene.object_start(spec)
        self.pos: Vec3 = start_position_m or self.anchor
        self.vel: Vec3 = (0.0, 0.0, 0.0)
        self.attached = spec.attached_at_start
        self.k_att = spec.attachment_stiffness_n_per_m
        self.c_att = 2.0 * self.p.attach_damping_ratio * math.sqrt(self.k_att * spec.mass_kg) if self.k_att else 0.0
        self.resting = not self.attached and abs(self.pos[2] - scene.rest_z(spec, self.pos[0], self.pos[1])) < 1e-9
        self.in_contact = False
        self.sticking = True
        self.offset: Vec3 = (0.0, 0.0, 0.0)  # object centre in the gripper frame
        self._oy = 0.0  # its offset along the closing axis (0: centred)
        self.grip_offset: tuple[float, float] = (0.0, 0.0)  # (x, z) where it was gripped
        self.force_n = 0.0
        self.max_force_n = 0.0
        self.damaged = False
        self.dropped = False
        self.slip_m = 0.0
        self.in_bowl = self.resting and scene.bowl.contains(self.pos[0], self.pos[1])
        self.events = Events()
        self.hitting_obstacle = False
        #: Were the fingers last seen wider than the object (None: not seen yet)? Kept across resync.
        self._was_open: bool | None = None
        self._fingers: Fingers | None = None
        self.time_s = 0.0

    # ---- queries ------------------------------------------------------------------------------
    @property
    def capacity_n(self) -> float:
        """Largest tangential force the two fingers can transmit now [N]."""
        return 2.0 * self.spec.friction * self.force_n

    @property
    def gel_depth_m(self) -> float:
        return self.grip.gel_depth(self.force_n) if self.in_contact else 0.0

    def status(self) -> ObjectStatus:
        return ObjectStatus(position_m=self.pos, held=self.in_contact, slipping=self.in_contact and not self.sticking,
                            dropped=self.dropped, attached=self.attached, damaged=self.damaged,
                            in_bowl=self.in_bowl, grip_force_n=self.force_n, max_force_n=self.max_force_n,
                            slip_m=self.slip_m)

    def contacts(self) -> dict[str, Contact]:
        """Per-gel contact: ``left`` sees the gripper's (x, z) offset, ``right`` the mirror image in x."""
        s = self.spec
        if not self.in_contact:
            return {"left": Contact(0.0, s.radius_m, s.shape), "right": Contact(0.0, s.radius_m, s.shape)}
        d = min(self.gel_depth_m, 0.01)
        ox, _, oz = self.offset
        return {"left": Contact(d, s.radius_m, s.shape, (ox, oz)),
                "right": Contact(d, s.radius_m, s.shape, (-ox, oz))}

    def required_friction_n(self, fingers: Fingers) -> float:
        """Tangential friction needed to carry the object with the fingers right now [N]."""
        n = rotate(_unit_quat(fingers.orientation_xyzw), (0.0, 1.0, 0.0))
        req = _sub(_mul(fingers.accel_mps2, self.spec.mass_kg), self._external(self.pos, self.vel))
        return _norm(_sub(req, _mul(n, _dot(req, n))))

    # ---- forces -------------------------------------------------------------------------------
    def _rest_z(self, x: float, y: float) -> float:
        return self.scene.rest_z(self.spec, x, y)

    def _external(self, pos: Vec3, vel: Vec3) -> Vec3:
        """Gravity, the support below the object (table, bowl, port / bunch), the attachment spring (not friction)."""
        m = self.spec.mass_kg
        f = (0.0, 0.0, -m * self.p.gravity)
        if self.attached:
            d = _sub(pos, self.anchor)
            f = _add(f, _add(_mul(d, -self.k_att), _mul(vel, -self.c_att)))
            if pos[2] <= self.anchor[2] + 1e-9:
                f = (f[0], f[1], f[2] + m * self.p.gravity)  # the port / bunch / truss carries it
        elif pos[2] <= self._rest_z(pos[0], pos[1]) + 1e-9 and f[2] < 0:
            f = (f[0], f[1], 0.0)  # standing on the table (or the bowl's floor): it carries the weight
        return f

    # ---- the step ------------------------------------------------------------------------------
    def resync(self, fingers: Fingers) -> None:
        """Take ``fingers`` as the current gripper without motion (after a gap in the robot state).

        Whether the fingers were open around the object before the gap is kept: fingers that closed
        onto it during the gap still grasp it."""
        self._fingers = fingers

    def step(self, fingers: Fingers, dt_s: float) -> None:
        """Advance ``dt_s`` seconds; ``fingers`` is the gripper at the end of the step."""
        if dt_s <= 0:
            self._fingers = fingers
            return
        prev = self._fingers or fingers
        q = _unit_quat(fingers.orientation_xyzw)
        n_sub = max(1, int(math.ceil(dt_s / self.p.substep_s - 1e-9)))
        h = dt_s / n_sub
        v_f = _mul(_sub(fingers.position_m, prev.position_m), 1.0 / dt_s)
        self._update_contact(fingers, prev, q)
        if not self.in_contact and (self.attached or self.resting):
            n_sub = 0  # nothing moves
            if self.attached:
                self.pos, self.vel = self.anchor, (0.0, 0.0, 0.0)
        for i in range(1, n_sub + 1):
            u = i / n_sub
            p_f = _add(prev.position_m, _mul(_sub(fingers.position_m, prev.position_m), u))
            if self.in_contact:
                self._substep_held(p_f, v_f, fingers.accel_mps2, q, h)
            else:
                self._substep_free(h)
        self._check_obstacle(fingers)
        if self.in_contact:
            # Sliding out while the fingers open is the operator letting go, not a drop.
            self._check_lost(opening=fingers.width_m > prev.width_m or fingers.width_speed_mps > 0)
        self._fingers = fingers
        self._was_open = fingers.width_m >= self.spec.width_m
        self.time_s += dt_s

    def _update_contact(self, fingers: Fingers, prev: Fingers, q: Quat) -> None:
        s = self.spec
        squeeze = s.width_m - fingers.width_m
        if self.in_contact:
            if squeeze <= 0:
                self._release(opened=fingers.width_m >= prev.width_m)
        else:
            o = rotate_inv(q, _sub(self.pos, fingers.position_m))
            between = (abs(o[0]) <= self.p.pad_half_x_m and abs(o[2]) <= self.p.pad_half_z_m
                       and abs(o[1]) <= max(fingers.width_m, s.width_m) / 2)
            # A grasp starts only as the fingers close past the object's width around it: fingers
            # already narrower than the object (e.g. right after it slid out) do not grasp it again.
            closing_onto = self._was_open is not False
            if between and squeeze > 0 and closing_onto:
                self.in_contact = True
                self.sticking = True
                self.resting = False
                self.in_bowl = False
                self.dropped = False
                # The fingers centre a free object between them; an attached one stays where its
                # stem / port holds it (the gels take up the difference).
                self._oy = o[1] if self.attached else 0.0
                self.offset = (o[0], self._oy, o[2])
                self.grip_offset = (o[0], o[2])
                self.slip_m = 0.0
                self.vel = fingers.linear_mps
                self.pos = _add(fingers.position_m, rotate(q, self.offset))
                self.events.grasps += 1
        self.force_n = self.grip.force(squeeze) if self.in_contact else 0.0
        if self.force_n > self.max_force_n:
            self.max_force_n = self.force_n
        if self.force_n > s.fragility_n and not self.damaged:
            self.damaged = True
            self.events.damage += 1

    def _release(self, opened: bool) -> None:
        self.in_contact = False
        self.sticking = True
        self.force_n = 0.0
        if opened:
            self.events.releases += 1
        else:
            self.dropped = True
            self.events.drops += 1
        if self.attached:
            self.pos, self.vel = self.anchor, (0.0, 0.0, 0.0)  # springs back onto its stem / into its port

    def touching_obstacle(self, fingers: Fingers) -> bool:
        """Does the hand (a cylinder around the fingers) or the object overlap the obstacle?"""
        ob, tz = self.scene.obstacle, self.scene.table_z_m
        x, y, z = fingers.position_m
        p = self.p
        hand = ob.hits_cylinder(x, y, fingers.width_m / 2 + p.hand_margin_m, z - p.pad_half_z_m, z + p.hand_height_m, tz)
        ox, oy, oz = self.pos
        h = self.spec.height_m / 2
        obj = ob.hits_cylinder(ox, oy, self.spec.width_m / 2, oz - h, oz + h, tz)
        return hand or obj

    def _check_obstacle(self, fingers: Fingers) -> None:
        if self.p.obstacle == "off":
            return
        hit = self.touching_obstacle(fingers)
        if hit and not self.hitting_obstacle:
            self.events.obstacle_hits += 1
            if self.p.obstacle == "knock" and self.in_contact:
                self.slip_m = self.spec.slip_limit_m
                self._release(opened=False)
        self.hitting_obstacle = hit

    def _check_lost(self, opening: bool) -> None:
        ox, _, oz = self.offset
        gx, gz = self.grip_offset
        self.slip_m = math.hypot(ox - gx, oz - gz)
        outside = abs(ox) > self.p.pad_half_x_m + self.spec.slip_limit_m or \
            abs(oz) > self.p.pad_half_z_m + self.spec.slip_limit_m
        if self.slip_m > self.spec.slip_limit_m or outside:
            self._release(opened=opening)

    def _load(self, pos: Vec3, vel: Vec3, a_f: Vec3, n: Vec3) -> tuple[float, Vec3, Vec3]:
        """(|tangential friction needed|, that friction, the external force) with the object at ``pos``."""
        f_ext = self._external(pos, vel)
        req = _sub(_mul(a_f, self.spec.mass_kg), f_ext)
        req_t = _sub(req, _mul(n, _dot(req, n)))
        return _norm(req_t), req_t, f_ext

    def _stick_to(self, p_f: Vec3, v_f: Vec3, a_f: Vec3, q: Quat, n: Vec3, cap: float) -> bool:
        """Move with the fingers for this sub-step if the friction can carry the object *there*."""
        cand = _add(p_f, rotate(q, self.offset))
        need, _, _ = self._load(cand, v_f, a_f, n)
        if need > cap:
            return False
        self.sticking = True
        self.pos, self.vel = cand, v_f
        return True

    def _substep_held(self, p_f: Vec3, v_f: Vec3, a_f: Vec3, q: Quat, h: float) -> None:
        m = self.spec.mass_kg
        n = rotate(q, (0.0, 1.0, 0.0))
        cap = self.capacity_n
        if self.sticking:
            if self._stick_to(p_f, v_f, a_f, q, n, cap):
                self._ground_clamp()
                self._detach_check()
                return
            self.sticking = False
            self.events.slip_onsets += 1
        need, req_t, f_ext = self._load(self.pos, self.vel, a_f, n)
        v_rel = _sub(self.vel, v_f)
        v_rel = _sub(v_rel, _mul(n, _dot(v_rel, n)))
        speed = _norm(v_rel)
        if speed > self.p.stick_speed_mps:
            f_fr = _mul(v_rel, -cap / speed)
        else:
            # Relative motion has stopped: stick again if the fingers can carry it.
            if need <= cap and self._stick_to(p_f, v_f, a_f, q, n, cap):
                self._ground_clamp()
                self._detach_check()
                return
            f_fr = _mul(req_t, cap / need) if need > 0 else (0.0, 0.0, 0.0)
        acc = _mul(_add(f_ext, f_fr), 1.0 / m)
        acc = _add(_sub(acc, _mul(n, _dot(acc, n))), _mul(n, _dot(a_f, n)))  # held along the closing axis
        v_new = _add(self.vel, _mul(acc, h))
        v_rel_new = _sub(v_new, v_f)
        v_rel_new = _sub(v_rel_new, _mul(n, _dot(v_rel_new, n)))
        if speed > self.p.stick_speed_mps and _dot(v_rel_new, v_rel) <= 0 and need <= cap \
                and self._stick_to(p_f, v_f, a_f, q, n, cap):
            pass  # kinetic friction brought the relative motion to rest within this sub-step: stuck
        else:
            self.vel = v_new
            self.pos = _add(self.pos, _mul(v_new, h))
            o = rotate_inv(q, _sub(self.pos, p_f))
            self.offset = (o[0], self._oy, o[2])
            self.pos = _add(p_f, rotate(q, self.offset))
        self._ground_clamp()
        self._detach_check()

    def _ground_clamp(self) -> None:
        z0 = self._rest_z(self.pos[0], self.pos[1])
        if self.pos[2] < z0:
            self.pos = (self.pos[0], self.pos[1], z0)
            if self.vel[2] < 0:
                self.vel = (self.vel[0], self.vel[1], 0.0)

    def _detach_check(self) -> None:
        if self.attached and _norm(_sub(self.pos, self.anchor)) >= self.spec.detach_travel_m:
            self.attached = False
            self.events.detached += 1

    def _substep_free(self, h: float) -> None:
        if self.attached:
            self.pos, self.vel = self.anchor, (0.0, 0.0, 0.0)
            return
        if self.resting:
            return
        g = self.p.gravity
        v = (self.vel[0], self.vel[1], self.vel[2] - g * h)
        pos = _add(self.pos, _mul(v, h))
        z0 = self._rest_z(pos[0], pos[1])
        if pos[2] <= z0:
            pos = (pos[0], pos[1], z0)
            v = (0.0, 0.0, 0.0)
            self.resting = True
            self.in_bowl = self.scene.bowl.contains(pos[0], pos[1])
            self.events.landings += 1
        self.pos, self.vel = pos, v


@dataclass
class Recorder:
    """Per-step trace for tests and plots (optional)."""

    t: list[float] = field(default_factory=list)
    status: list[ObjectStatus] = field(default_factory=list)

    def add(self, t: float, st: ObjectStatus) -> None:
        self.t.append(t)
        self.status.append(st)
