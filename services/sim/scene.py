"""The paper's set-up (Section V, Fig. "Experimental setup") as geometry for the simulated world.

Frame: the robot base frame, x forward, y to the robot's left, z up, metres; the Panda stands on
the table, so the table top is at ``table_z_m`` (0 by default). The task: take the object from its
start pose on the robot's right, go around (or over) the obstacle, a yellow mustard bottle, and put
the object into the bowl on the robot's left.

- object start: on the table at (0.50, -0.20), centre at half its height. The attached objects
  start where their attachment holds them: the AUX plug upright in a port on a 30 mm high device,
  the grape on top of its bunch, the tomato on its truss (the bunch, the truss and the device are
  not modelled as bodies, only as the attachment's anchor).
- obstacle: the YCB mustard bottle (95 x 58 x 191 mm) standing at (0.50, 0.02), a vertical cylinder
  of radius 48 mm (it covers the bottle's long side) and 0.19 m height.
- bowl: centre (0.50, 0.24), inner radius 75 mm, floor 10 mm above the table, rim 60 mm high.

Two scenes share this geometry and differ only in where the robot is expected to start:
``paper`` (the robot starts wherever its commander starts, e.g. the ready pose above the table) and
``grasp`` (for ``t2h up --sim``: the gripper starts open around the object, the plum by default,
so an operator feels the grasp within a second or two of closing). The world cannot move the
robot: :meth:`Scene.gripper_start` is what the commander's kinematic backend must be told
(``commander.kinematic.start_position_m``, ``start_orientation_xyzw``, ``gripper_start_width_m``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from t2h.schemas.types import Vec3

from .objects import ObjectSpec

#: Gripper pointing straight down (a top-down grasp, fingers closing along the base y axis).
TOP_DOWN_XYZW: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
#: Opening beyond the object's width when the ``grasp`` scene starts [m]: 1.2 s of closing at the
#: paper's 5 mm/s before first touch.
GRASP_START_MARGIN_M = 0.006
#: Franka Hand widest opening [m].
MAX_GRIPPER_WIDTH_M = 0.08


@dataclass(frozen=True)
class Bowl:
    center_xy: tuple[float, float] = (0.50, 0.24)
    radius_m: float = 0.075  # inner radius at the floor
    floor_height_m: float = 0.01  # above the table
    rim_height_m: float = 0.06  # above the table

    def contains(self, x: float, y: float) -> bool:
        return math.hypot(x - self.center_xy[0], y - self.center_xy[1]) <= self.radius_m


@dataclass(frozen=True)
class Obstacle:
    """An upright cylinder standing on the table."""

    name: str = "mustard_bottle"
    center_xy: tuple[float, float] = (0.50, 0.02)
    radius_m: float = 0.048
    height_m: float = 0.19

    def hits_cylinder(self, x: float, y: float, radius_m: float, z_lo: float, z_hi: float, table_z: float) -> bool:
        """Does an upright cylinder (axis at x, y; z_lo..z_hi) overlap the obstacle?"""
        if z_hi < table_z or z_lo > table_z + self.height_m:
            return False
        return math.hypot(x - self.center_xy[0], y - self.center_xy[1]) < radius_m + self.radius_m

    def hits_box(self, lo: Vec3, hi: Vec3, table_z: float) -> bool:
        """Does an axis-aligned box overlap the obstacle?"""
        if hi[2] < table_z or lo[2] > table_z + self.height_m:
            return False
        cx, cy = self.center_xy
        nx = min(max(cx, lo[0]), hi[0])  # closest point of the box to the axis
        ny = min(max(cy, lo[1]), hi[1])
        return math.hypot(nx - cx, ny - cy) < self.radius_m


@dataclass(frozen=True)
class GripperStart:
    """Where the commander should start the gripper for a scene."""

    position_m: Vec3
    orientation_xyzw: tuple[float, float, float, float]
    width_m: float


@dataclass(frozen=True)
class Scene:
    name: str = "paper"
    table_z_m: float = 0.0
    object_xy: tuple[float, float] = (0.50, -0.20)
    bowl: Bowl = field(default_factory=Bowl)
    obstacle: Obstacle = field(default_factory=Obstacle)
    #: Height of the attachment's anchor (the object's centre) above the table, per attached object.
    anchor_heights_m: tuple[tuple[str, float], ...] = (("aux", 0.0475), ("grape", 0.055), ("tomato", 0.03))
    gripper_starts_around_object: bool = False

    def rest_z(self, spec: ObjectSpec, x: float, y: float) -> float:
        """Height of the object's centre when it rests at (x, y): on the bowl's floor or the table."""
        floor = self.bowl.floor_height_m if self.bowl.contains(x, y) else 0.0
        return self.table_z_m + floor + spec.height_m / 2

    def object_start(self, spec: ObjectSpec) -> Vec3:
        """The object's centre at the start."""
        x, y = self.object_xy
        anchors = dict(self.anchor_heights_m)
        if spec.attached_at_start and spec.name in anchors:
            return (x, y, self.table_z_m + anchors[spec.name])
        return (x, y, self.rest_z(spec, x, y))

    def gripper_start(self, spec: ObjectSpec) -> GripperStart:
        """The grasp scene's start: top-down, TCP at the object's centre, open 6 mm wider than it."""
        return GripperStart(self.object_start(spec), TOP_DOWN_XYZW,
                            min(MAX_GRIPPER_WIDTH_M, spec.width_m + GRASP_START_MARGIN_M))


SCENE_NAMES = ("paper", "grasp")


def make_scene(name: str = "paper", table_z_m: float = 0.0) -> Scene:
    """``paper``: Section V's set-up; ``grasp``: the same, with the gripper starting around the object."""
    if name not in SCENE_NAMES:
        raise ValueError(f"unknown scene {name!r}; one of {', '.join(SCENE_NAMES)}")
    return Scene(name=name, table_z_m=table_z_m, gripper_starts_around_object=(name == "grasp"))
