"""The protocol of Section V: which runs, with which seeds, and the paper's Table I to compare with.

The experienced operator moves each of the nine objects three times without and three times with
the partial autonomy (PA); non-experienced user 1 twice per object without PA, non-experienced
user 2 twice with PA: 90 runs. Each run has a stable seed of its own (same run, same seed,
whatever else is selected).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

from t2h.services.harness.sim_operator.logic import PROFILES
from t2h.services.sim import objects

ROBOT = "panda"
SIM_NOTE = ("These numbers come from a SIMULATION (simulated operators, sensors, robot and objects); they are "
            "NOT the paper's measurements. The paper's Table I values are listed beside them for comparison only.")

#: Table I of the paper: object -> group -> PA -> (duration s, min opening cm, #slip) as (mean, std).
PAPER_TABLE: dict[str, dict[str, dict[str, dict[str, tuple[float, float] | None]]]] = {}


def _paper(obj, e_off, e_on, n_off, n_on):
    PAPER_TABLE[obj] = {
        "experienced": {"off": {"duration_s": e_off[0], "min_opening_cm": e_off[1], "slips": None},
                        "on": {"duration_s": e_on[0], "min_opening_cm": e_on[1], "slips": e_on[2]}},
        "non-experienced": {"off": {"duration_s": n_off[0], "min_opening_cm": n_off[1], "slips": None},
                            "on": {"duration_s": n_on[0], "min_opening_cm": n_on[1], "slips": n_on[2]}},
    }


#            experienced PA off             experienced PA on                         non-exp PA off                  non-exp PA on
_paper("bottle", ((29.4, 2.1), (3.16, 0.52)), ((28.1, 5.2), (2.64, 0.51), (2.7, 0.9)), ((49.0, 7.6), (3.24, 0.33)), ((43.3, 4.3), (2.27, 0.03), (1.0, 0.0)))
_paper("cup", ((31.4, 3.1), (3.96, 0.09)), ((30.8, 3.6), (4.04, 0.14), (1.7, 0.5)), ((47.4, 5.7), (3.75, 0.13)), ((36.4, 0.5), (4.25, 0.13), (1.5, 0.5)))
_paper("aux", ((41.3, 7.6), (0.90, 0.05)), ((36.9, 3.5), (0.89, 0.00), (5.0, 0.8)), ((39.8, 11.8), (0.72, 0.03)), ((44.0, 9.3), (0.83, 0.05), (6.5, 1.5)))
_paper("box", ((33.0, 2.5), (5.04, 0.34)), ((26.6, 1.4), (5.19, 0.06), (1.0, 0.0)), ((28.8, 5.9), (5.09, 0.09)), ((40.5, 0.4), (4.61, 0.58), (1.0, 0.0)))
_paper("nut", ((35.4, 1.8), (1.53, 0.22)), ((26.1, 2.3), (1.53, 0.34), (2.7, 1.2)), ((52.7, 13.2), (1.07, 0.17)), ((50.7, 3.1), (1.44, 0.20), (2.5, 0.5)))
_paper("lime", ((28.4, 3.0), (4.95, 0.09)), ((25.5, 3.0), (4.83, 0.14), (1.0, 0.0)), ((38.3, 0.1), (4.44, 0.02)), ((45.1, 0.4), (4.75, 0.00), (1.0, 0.0)))
_paper("plum", ((27.6, 2.3), (4.59, 0.20)), ((27.7, 4.3), (4.33, 0.19), (1.0, 0.0)), ((43.4, 1.0), (3.78, 0.08)), ((37.7, 0.8), (3.98, 0.02), (1.0, 0.0)))
_paper("grape", ((44.3, 3.4), (1.68, 0.11)), ((38.0, 3.2), (1.75, 0.18), (1.0, 0.0)), ((102.5, 22.1), (1.30, 0.00)), ((33.7, 2.0), (1.56, 0.09), (1.0, 0.0)))
_paper("tomato", ((33.8, 5.2), (2.73, 0.28)), ((31.8, 1.0), (3.20, 0.10), (1.0, 0.0)), ((60.0, 29.3), (2.48, 0.65)), ((35.1, 1.6), (2.56, 0.15), (1.0, 0.0)))

LABELS = {"bottle": "Bottle", "cup": "Cup", "aux": "AUX", "box": "Box", "nut": "Nut", "lime": "Lime", "plum": "Plum",
          "grape": "Grape", "tomato": "Tomato"}

@dataclass(frozen=True)
class RunSpec:
    index: int
    object: str
    profile: str
    group: str  # experienced | non-experienced
    pa: bool
    repeat: int
    seed: int

    @property
    def label(self) -> str:
        return f"{self.object}/{self.profile}/PA {'on' if self.pa else 'off'}/#{self.repeat + 1}"


#: (profile, PA, runs per object) of the paper's protocol.
PAPER_CELLS: tuple[tuple[str, bool, int], ...] = (
    ("experienced", False, 3), ("experienced", True, 3), ("novice_1", False, 2), ("novice_2", True, 2),
)


def run_seed(base: int, obj: str, profile: str, pa: bool, repeat: int) -> int:
    """A stable per-run seed (same run, same seed, whatever else is selected)."""
    return zlib.crc32(f"{base}/{obj}/{profile}/{int(pa)}/{repeat}".encode()) & 0x7FFFFFFF


def build_protocol(object_names: list[str], runs: int | None = None, quick: bool = False, seed: int = 0,
                   cells: tuple[tuple[str, bool, int], ...] = PAPER_CELLS) -> list[RunSpec]:
    """The run list: ``runs`` overrides the per-cell repeat count; ``quick`` = the experienced operator
    only, once per object with and once without PA."""
    if quick:
        cells = (("experienced", False, 1), ("experienced", True, 1))
    out: list[RunSpec] = []
    for obj in object_names:
        objects.get(obj)
        for profile, pa, n in cells:
            group = "experienced" if PROFILES[profile].experienced else "non-experienced"
            for r in range(runs if runs is not None else n):
                out.append(RunSpec(len(out), obj, profile, group, pa, r, run_seed(seed, obj, profile, pa, r)))
    return out

