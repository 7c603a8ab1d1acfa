"""The paper's nine objects (Section V) as data for the simulated world.

Each object is a plain, frozen record; nothing here computes anything beyond the object's own
force law. The values are plausible, not measured: the reasoning for each is in the table below
and in the comment next to each entry.

Conventions
-----------
- ``width_m``: distance between the two gel surfaces at first touch (the object's size across the
  grasp). It is a little above the paper's Table I minimum openings, which are the width *minus*
  the squeeze the operators applied: the object's own compression plus the compression of the two
  gels (see :mod:`services.sim.physics`, where the gel and the object are springs in series).
- force law: ``F = stiffness_n_per_m * 1 mm * (delta / 1 mm) ** exponent`` for a compression
  ``delta`` of the object (both sides together). ``stiffness_n_per_m`` is therefore the secant
  stiffness at 1 mm; ``exponent`` 1 for thin shells (bottle, cup, carton), 1.5 (Hertz, a curved
  elastic body) for fruit and the nut.
- ``fragility_n``: the grip force above which the object is damaged (bruised, split, cracked,
  buckled). ``detach_n``: the extra pull, on top of the object's weight, needed to unplug the AUX
  connector or to detach the grape / the tomato from its stem; 0 for objects that need none.
  ``detach_travel_m``: how far the attachment (stem, plug contacts) stretches before it lets go.
- ``shape`` / ``radius_m``: what the object presses onto a gel, for the ``sim`` sensor driver
  (:class:`schemas.messages.SimContact`): a sphere or a cylinder of that curvature radius.
  The Tetra Pak carton is a large-radius sphere: a filled carton's faces bulge, and a truly flat
  face would cover the whole gel at the first 0.05 mm and saturate the variation ratio at once.
- ``slip_limit_m``: how far the object can slide along the fingers before the grasp is lost
  (about the length of the contact patch / the part of the object the fingers can slide along).

Summary (width / force law / mass / mu / fragility / detach):

=========  ======  =================  =======  ====  =========  ==========================
object     width   F(1 mm), exponent  mass     mu    fragility  detach (travel)
=========  ======  =================  =======  ====  =========  ==========================
bottle     34 mm   1.0 N, 1.0         120 g    0.45  40 N       -
cup        44 mm   0.5 N, 1.0         25 g     0.5   12 N       -
aux        11.5mm  300 N, 1.0         15 g     0.6   200 N      6 N (2 mm)
box        53 mm   3.0 N, 1.0         220 g    0.5   30 N       -
nut        16 mm   100 N, 1.5         1.2 g    0.4   35 N       -
lime       52 mm   4.0 N, 1.5         70 g     0.6   50 N       -
plum       48 mm   1.2 N, 1.5         60 g     0.5   30 N       -
grape      20 mm   0.55 N, 1.5        6 g      0.6   8 N        2 N (4 mm)
tomato     35 mm   1.2 N, 1.5         15 g     0.6   30 N       4 N (5 mm)
=========  ======  =================  =======  ====  =========  ==========================
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Shape = Literal["sphere", "cylinder", "box"]

#: Reference compression of the force law [m].
REF_COMPRESSION_M = 0.001


@dataclass(frozen=True)
class ObjectSpec:
    """One graspable object. SI units throughout (m, kg, N)."""

    name: str
    width_m: float  # across the grasp, gel to gel, at first touch
    height_m: float  # vertical size as it stands on the table (it rests with its centre at height/2)
    stiffness_n_per_m: float  # secant stiffness at 1 mm of compression
    exponent: float  # force-law exponent (1 shell, 1.5 Hertz)
    mass_kg: float
    friction: float  # Coulomb coefficient against the gel, static = kinetic
    fragility_n: float  # grip force above which it is damaged
    detach_n: float = 0.0  # extra pull to unplug / detach from the stem (0 = free object)
    detach_travel_m: float = 0.0  # stretch of the attachment when it lets go
    shape: Shape = "sphere"
    radius_m: float = 0.01  # curvature radius of the surface pressed onto the gel
    slip_limit_m: float = 0.01  # slide along the fingers beyond which the grasp is lost
    description: str = ""

    def __post_init__(self) -> None:
        for name in ("width_m", "height_m", "stiffness_n_per_m", "exponent", "mass_kg", "friction",
                     "fragility_n", "radius_m", "slip_limit_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{self.name}: {name} must be > 0")
        if self.detach_n < 0 or self.detach_travel_m < 0:
            raise ValueError(f"{self.name}: detach_n and detach_travel_m must be >= 0")
        if self.detach_n > 0 and self.detach_travel_m <= 0:
            raise ValueError(f"{self.name}: an attached object needs detach_travel_m > 0")

    @property
    def attached_at_start(self) -> bool:
        return self.detach_n > 0

    @property
    def attachment_stiffness_n_per_m(self) -> float:
        """Spring constant of the stem / plug: it lets go at ``detach_n`` after ``detach_travel_m``."""
        return self.detach_n / self.detach_travel_m if self.detach_n > 0 else 0.0

    @property
    def weight_n(self) -> float:
        return self.mass_kg * 9.81

    def force_n(self, compression_m: float) -> float:
        """Force of the object alone compressed by ``compression_m`` (both sides together) [N]."""
        if compression_m <= 0:
            return 0.0
        return self.stiffness_n_per_m * REF_COMPRESSION_M * (compression_m / REF_COMPRESSION_M) ** self.exponent

    def compression_m(self, force_n: float) -> float:
        """Inverse of :meth:`force_n`."""
        if force_n <= 0:
            return 0.0
        return REF_COMPRESSION_M * (force_n / (self.stiffness_n_per_m * REF_COMPRESSION_M)) ** (1.0 / self.exponent)


OBJECTS: dict[str, ObjectSpec] = {
    o.name: o
    for o in (
        # Plastic gel bottle (a ~100 ml travel bottle), standing, grasped across its 34 mm body.
        # Squeezable PE shell: ~1 N/mm, linear. Damage = the cap pops / gel squirts at ~40 N.
        # PE is slippery on silicone (mu 0.45); 120 g of bottle and gel need ~1.3 N of grip, a
        # couple of mm of squeeze: the paper's #slip 2.7 with PA (1 mm per tightening).
        # Table I: 2.3-3.2 cm minimum openings (a squeezed shell), hence 34 mm.
        ObjectSpec("bottle", width_m=0.034, height_m=0.13, stiffness_n_per_m=1000.0, exponent=1.0, mass_kg=0.12,
                   friction=0.45, fragility_n=40.0, shape="cylinder", radius_m=0.017, slip_limit_m=0.02,
                   description="plastic gel bottle"),
        # Thin-walled plastic cup, 44 mm at the grasp height (Table I up to 4.25 cm). Very soft
        # (0.5 N/mm) and light (25 g); buckles / cracks at ~12 N.
        ObjectSpec("cup", width_m=0.044, height_m=0.09, stiffness_n_per_m=500.0, exponent=1.0, mass_kg=0.025,
                   friction=0.5, fragility_n=12.0, shape="cylinder", radius_m=0.022, slip_limit_m=0.02,
                   description="plastic cup"),
        # 3.5 mm AUX plug, fully inserted in its port, plug body ~11.5 mm across (Table I: 0.7-0.9
        # cm openings = 2.5-4.5 mm of squeeze, nearly all of it in the gels: the plug is rigid).
        # A consumer jack releases at ~5-10 N of pull after ~2 mm of contact travel: 6 N. With
        # mu 0.6 the grip must exceed 5 N before it unplugs: the most slips of all objects with
        # PA (paper: 5-6.5), since each 1 mm tightening adds only a few N through the gels.
        # Nothing the hand can do damages it (fragility above the hand's 70 N).
        ObjectSpec("aux", width_m=0.0115, height_m=0.035, stiffness_n_per_m=300000.0, exponent=1.0, mass_kg=0.015,
                   friction=0.6, fragility_n=200.0, detach_n=6.0, detach_travel_m=0.002, shape="cylinder",
                   radius_m=0.0055, slip_limit_m=0.012, description="AUX connector, plugged in"),
        # Small (200 ml) Tetra Pak carton, standing, grasped across its 53 mm side (Table I ~5.1 cm).
        # Full of liquid: stiff-ish bulged faces (3 N/mm); crushed (juice out of the straw hole)
        # at ~30 N. 220 g, coated board on silicone mu 0.5: needs ~2.2 N, little margin.
        ObjectSpec("box", width_m=0.053, height_m=0.105, stiffness_n_per_m=3000.0, exponent=1.0, mass_kg=0.22,
                   friction=0.5, fragility_n=30.0, shape="sphere", radius_m=0.06, slip_limit_m=0.025,
                   description="Tetra Pak box"),
        # In-shell pistachio lying on the table, grasped across its 16 mm width (Table I 1.1-1.5
        # cm). Hard shell (Hertz, 100 N at 1 mm): the gels take the squeeze. Shells split at
        # ~30-50 N: 35 N. 1.2 g, smooth shell mu 0.4.
        ObjectSpec("nut", width_m=0.016, height_m=0.013, stiffness_n_per_m=100000.0, exponent=1.5, mass_kg=0.0012,
                   friction=0.4, fragility_n=35.0, shape="sphere", radius_m=0.007, slip_limit_m=0.004,
                   description="pistachio nut"),
        # Lime, 52 mm (Table I 4.4-5.0 cm), firm peel (Hertz, 4 N at 1 mm), bruises at ~50 N. 70 g.
        ObjectSpec("lime", width_m=0.052, height_m=0.05, stiffness_n_per_m=4000.0, exponent=1.5, mass_kg=0.07,
                   friction=0.6, fragility_n=50.0, shape="sphere", radius_m=0.026, slip_limit_m=0.012,
                   description="lime"),
        # Plum, 48 mm (Table I 3.8-4.6 cm: a ripe plum gives a lot), soft (Hertz, 1.2 N at 1 mm):
        # 30 N (bruise / split skin) after ~8.5 mm of its own compression. Waxy bloom: mu 0.5. 60 g.
        ObjectSpec("plum", width_m=0.048, height_m=0.046, stiffness_n_per_m=1200.0, exponent=1.5, mass_kg=0.06,
                   friction=0.5, fragility_n=30.0, shape="sphere", radius_m=0.024, slip_limit_m=0.012,
                   description="plum"),
        # Table-grape berry on its bunch, 20 mm across (Table I 1.3-1.75 cm). Very soft (0.55 N at
        # 1 mm, ~4 N at 20 % compression as in berry-firmness tests); the skin splits at ~8 N.
        # The pedicel lets go at ~2 N after ~4 mm of stretch. 6 g, mu 0.6 (moist skin).
        ObjectSpec("grape", width_m=0.020, height_m=0.022, stiffness_n_per_m=550.0, exponent=1.5, mass_kg=0.006,
                   friction=0.6, fragility_n=8.0, detach_n=2.0, detach_travel_m=0.004, shape="sphere",
                   radius_m=0.01, slip_limit_m=0.006, description="grape berry on its stem"),
        # Cocktail tomato on the vine, 35 mm (Table I 2.5-3.2 cm), Hertz 1.2 N at 1 mm, bruises at
        # ~30 N. Detaching at the knuckle of the pedicel: ~4 N after ~5 mm. 15 g, mu 0.6.
        ObjectSpec("tomato", width_m=0.035, height_m=0.033, stiffness_n_per_m=1200.0, exponent=1.5, mass_kg=0.015,
                   friction=0.6, fragility_n=30.0, detach_n=4.0, detach_travel_m=0.005, shape="sphere",
                   radius_m=0.0175, slip_limit_m=0.008, description="tomato on the vine"),
    )
}

#: The paper's order (Table I).
NAMES: tuple[str, ...] = ("bottle", "cup", "aux", "box", "nut", "lime", "plum", "grape", "tomato")
ObjectName = Literal["bottle", "cup", "aux", "box", "nut", "lime", "plum", "grape", "tomato"]


def get(name: str) -> ObjectSpec:
    """The object called ``name`` (one of :data:`NAMES`)."""
    try:
        return OBJECTS[name]
    except KeyError:
        raise ValueError(f"unknown object {name!r}; one of {', '.join(NAMES)}") from None


def markdown_table() -> str:
    """The objects as a Markdown table (docs/world.md embeds exactly this; a test keeps them in sync)."""
    rows = ["| object | width [mm] | F at 1 mm [N], exponent | mass [g] | friction | fragility [N] "
            "| detach [N] (travel [mm]) | shape, radius [mm] | slip limit [mm] |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name in NAMES:
        o = OBJECTS[name]
        detach = f"{o.detach_n:g} ({o.detach_travel_m * 1000:g})" if o.detach_n > 0 else "-"
        rows.append(f"| {name} ({o.description}) | {o.width_m * 1000:g} | "
                    f"{o.stiffness_n_per_m * REF_COMPRESSION_M:g}, {o.exponent:g} | {o.mass_kg * 1000:g} | "
                    f"{o.friction:g} | {o.fragility_n:g} | {detach} | {o.shape}, {o.radius_m * 1000:g} | "
                    f"{o.slip_limit_m * 1000:g} |")
    return "\n".join(rows) + "\n"
