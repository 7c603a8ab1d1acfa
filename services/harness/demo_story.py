"""What ``t2h demo`` shows of its two runs (partial autonomy off and on): task phases, outcomes, the figure.

Pure helpers on a run's trace (:meth:`~.experiment.recorder.Recorder.feedback_trace`, times in
simulated s since the operator's first controller state) and the operator's event log (the
phases of :mod:`t2h.services.harness.sim_operator.logic`, from its result file): no Zenoh. The
figure puts the two runs side by side, like the paper's Fig. 6 and the #slip / duration columns of
Table I: f, gripper opening, grip force and the object's slide in the fingers over time, the task
phases as bands, the autonomy's slip detections and tightenings, the drops.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: The operator's phases grouped into the task's steps as the paper names them (None: not shown).
STEP_OF_PHASE: dict[str, str | None] = {
    "wait": None, "calibrate": "calibrate", "approach": "approach", "descend": "approach", "close": "close",
    "settle": "close", "detach": "detach", "lift": "lift", "carry": "carry", "lower": "place",
    "release": "place", "retreat": "retreat", "recover": "re-grasp", "done": None, "failed": None,
}
STEP_COLOURS: dict[str, str] = {
    "calibrate": "#dddddd", "approach": "#cfe2f3", "close": "#fce5cd", "detach": "#e1d5e7", "lift": "#d9ead3",
    "carry": "#d0e0e3", "place": "#ead1dc", "retreat": "#eeeeee", "re-grasp": "#f4cccc",
}


@dataclass(frozen=True)
class Step:
    name: str
    t0_s: float
    t1_s: float


def task_steps(events: list[dict], t_end_s: float) -> list[Step]:
    """The task's steps (approach, close, detach, lift, carry, place, ...) as time spans.

    ``events``: the operator's phase changes (``{"t": s, "what": phase, ...}``, oldest first);
    ``t_end_s``: where the last step ends. Consecutive phases of one step are merged; a regrip
    (a "close" while carrying) is a step of its own."""
    steps: list[Step] = []
    for i, ev in enumerate(events):
        name = STEP_OF_PHASE.get(ev["what"])
        t1 = events[i + 1]["t"] if i + 1 < len(events) else t_end_s
        if name is None or t1 <= ev["t"]:
            continue
        if steps and steps[-1].name == name and abs(steps[-1].t1_s - ev["t"]) < 1e-6:
            steps[-1] = Step(name, steps[-1].t0_s, t1)
        else:
            steps.append(Step(name, ev["t"], t1))
    return steps


def step_at(steps: list[Step], t_s: float) -> str | None:
    """The step under way at ``t_s`` (None: before the first / after the last)."""
    for s in steps:
        if s.t0_s <= t_s < s.t1_s:
            return s.name
    return None


def outcome(pa: bool, run: dict) -> str:
    """One line: what happened to the object in this run (from the measurements, not the operator)."""
    lost = run["drops"]
    if lost:
        what = f"slipped out of the fingers {'once' if lost == 1 else f'{lost} times'}"
        if run["result"] == "placed":
            what += ", re-grasped harder, placed"
        else:
            what += f", not placed ({run['result']})"
    elif run["result"] == "placed":
        what = "held all the way, placed"
    else:
        what = f"not placed ({run['result']})"
    if pa:
        n = run["slips"]
        what += f"; {n} slip{'s' if n != 1 else ''} detected"
    return what


def plot_runs(runs: dict[str, dict], path: Path, title: str, needed_grip_n: float | None,
              slip_limit_m: float | None) -> Path:
    """The two runs side by side (``runs["off"]``, ``runs["on"]``: a trace with ``steps`` and
    ``outcome``): the task's steps as a ribbon on top, then f, gripper opening, grip force and the
    slide in the fingers (shown while the object is held), on one time axis for both runs."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [k for k in ("off", "on") if k in runs]
    fig, axes = plt.subplots(5, len(cols), figsize=(6.6 * len(cols), 9.0), sharex=True, sharey="row", squeeze=False,
                             gridspec_kw={"height_ratios": [0.42, 1.4, 1.0, 1.0, 1.0]})
    t_max = max(max([*r["t_s"], *r["object_t_s"], 1.0]) for r in runs.values())
    for j, k in enumerate(cols):
        tr = runs[k]
        ax_p, ax_f, ax_w, ax_g, ax_s = axes[:, j]
        steps = [Step(**s) for s in tr["steps"]]
        for s in steps:
            colour = STEP_COLOURS.get(s.name, "#ffffff")
            ax_p.axvspan(s.t0_s, s.t1_s, color=colour, lw=0)
            for ax in axes[1:, j]:
                ax.axvspan(s.t0_s, s.t1_s, color=colour, alpha=0.45, lw=0)
            span = s.t1_s - s.t0_s
            if span > 0.012 * t_max:
                ax_p.text((s.t0_s + s.t1_s) / 2, 0.5, s.name, ha="center", va="center", fontsize=7,
                          rotation=0 if span > 0.08 * t_max else 90)
        ax_p.set_yticks([])
        ax_p.set_ylim(0, 1)
        ax_p.set_title(f"partial autonomy {k.upper()}: {tr['outcome']}", fontsize=9)
        for ax in axes[1:, j]:
            ax.grid(alpha=0.3)
        ax_f.plot(tr["t_s"], tr["f"], color="tab:red", lw=1.0, label="haptic feedback f")
        ax_w.plot(tr["width_t_s"], [w * 1000 for w in tr["width_m"]], color="tab:blue", lw=1.2,
                  label="gripper opening")
        ax_g.plot(tr["object_t_s"], tr["grip_force_n"], color="tab:purple", lw=1.0, label="grip force")
        # While held and before the release: opening the fingers over the bowl lets it slide on purpose.
        slide = [x * 1000 if h and step_at(steps, t) not in ("place", "retreat") else math.nan
                 for t, x, h in zip(tr["object_t_s"], tr["slide_m"], tr["held"])]
        ax_s.plot(tr["object_t_s"], slide, color="tab:brown", lw=1.2, label="slide in the fingers (while held)")
        if needed_grip_n:
            ax_g.axhline(needed_grip_n, color="k", ls="--", lw=0.8,
                         label=f"needed to pull it off its stem ({needed_grip_n:.1f} N)")
        if slip_limit_m:
            ax_s.axhline(slip_limit_m * 1000, color="k", ls="--", lw=0.8,
                         label=f"slips out beyond {slip_limit_m * 1000:.0f} mm")
        closing = [t for t in tr["slip_events_s"] if step_at(steps, t) == "close"]
        for i, t in enumerate(closing):
            ax_f.axvline(t, color="tab:cyan", ls=":", lw=1.6,
                         label="PA slip detection while closing (the contact still grows)" if i == 0 else None)
        for i, t in enumerate([t for t in tr["slip_events_s"] if t not in closing]):
            ax_f.axvline(t, color="tab:blue", ls="--", lw=1.4, label="PA slip detection" if i == 0 else None)
        for i, t in enumerate(tr["tightens_s"]):
            ax_w.axvline(t, color="tab:green", ls="--", lw=1.0,
                         label="PA asks to tighten by 1 mm (applied unless the operator drives the gripper)"
                         if i == 0 else None)
        for i, t in enumerate(tr["drops_s"]):
            for ax in (ax_f, ax_s):
                ax.axvline(t, color="black", ls="-", lw=1.6,
                           label="the grape slips out of the fingers" if i == 0 else None)
        if tr.get("t_end_s"):
            ax_f.axvline(tr["t_end_s"], color="tab:green", lw=1.0, alpha=0.8, label="in the bowl")
        ax_f.set_ylim(-0.02, 1.05)
        for ax in axes[1:, j]:
            ax.legend(loc="upper right", fontsize=6.5)
    for ax, label in zip(axes[:, 0], ("task", "f", "opening [mm]", "grip force [N]", "slide [mm]")):
        ax.set_ylabel(label)
    for ax in axes[-1, :]:
        ax.set_xlabel("time since the operator started [s, simulated]")
        ax.set_xlim(0, t_max * 1.01)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
