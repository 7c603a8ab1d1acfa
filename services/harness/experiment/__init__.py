"""``t2h experiment``: the paper's Section V experiment, in simulation, every service its own process.

The protocol (Section V): the experienced operator moves each of the nine objects from its start
pose around the obstacle (the mustard bottle) into the bowl three times without and three times
with the partial autonomy (PA) for slip prevention; non-experienced user 1 twice per object
without PA, non-experienced user 2 twice with PA: 90 runs. Here the operators are the simulated
ones of :mod:`t2h.services.harness.sim_operator`, acting only on the haptic feedback and the visible
robot / object motion.

Processes over Zenoh (loopback, one router): ``t2h router``, ``t2h sensor`` (sim driver, two
DIGIT-like gels) and ``t2h haptics`` for the whole experiment; per run ``t2h autonomy`` (enabled or
not), ``t2h commander`` (kinematic backend), ``t2h world`` (the run's object) and ``t2h sim-operator``
(the simulated person), started fresh so no state leaks from one run into the next.
Everything runs faster than real time on the shared clock (``clock.speed``, ``clock.epoch_ns`` given
to every process); all measurements are in simulated time from the messages' stamps.

Measured per run, from the Zenoh streams (not from the operator's own account):
- duration: first deadman press -> the object rests in the bowl, released [s];
- minimum gripper opening while the object is in the fingers [cm] (the paper's compression proxy);
- #slip: the autonomy's slip events (PA on only, as in the paper);
- also: drops, regrasps, damage (grip force above the object's fragility), success.

Outputs (``--out``, default ``out/experiment``): ``table.csv`` (plain CSV, the paper's numbers in
columns beside ours), ``table.json`` (the same rows with the simulation note and the run's meta),
``table.txt`` (the printed table), ``runs.json`` (every run), ``feedback_grape.png`` (f over time
for the grape, experienced operator, without and with PA, slip events marked), process logs.

THE NUMBERS ARE FROM A SIMULATION, NOT THE PAPER'S MEASUREMENTS: the paper's are listed next to
them for comparison only.

The package, by job: :mod:`.protocol` (the run list, seeds, the paper's Table I), :mod:`.recorder`
(what a run measured, from the streams), :mod:`.runner` (the processes, run by run, through the
launcher), :mod:`.progress` (the terminal), :mod:`.report` (Table I rows, CSV / JSON, text),
:mod:`.plots` (the feedback figure), :mod:`.cli` (``t2h experiment``).
"""
from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from .cli import main as run  # the runner (and Zenoh) only when the command runs

    return run(argv)
