"""The experiment's figure: the haptic feedback f over one object's run, without and with PA."""
from __future__ import annotations

from pathlib import Path


def plot_feedback(traces: dict[str, dict], path: Path, obj: str = "grape") -> Path | None:
    """f over time for one object, without (top) and with (bottom) PA, slip events marked."""
    panels = [(k, traces.get(f"{obj}/{k}")) for k in ("off", "on")]
    panels = [(k, t) for k, t in panels if t is not None]
    if not panels:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.8 * len(panels) + 0.6), sharex=True, squeeze=False)
    for ax, (k, tr) in zip(axes[:, 0], panels):
        ax.plot(tr["t_s"], tr["f"], color="tab:red", lw=1.2, label="haptic feedback f")
        for i, t in enumerate(tr["slip_events_s"]):
            ax.axvline(t, color="tab:blue", ls="--", lw=1.2, label="slip detected by PA (tighten 1 mm)" if i == 0 else None)
        for i, t in enumerate(tr["drops_s"]):
            ax.axvline(t, color="black", ls=":", lw=1.5, label="object lost from the fingers (world)" if i == 0 else None)
        for i, t in enumerate(tr["slip_onsets_s"]):
            ax.plot([t], [1.02], marker="v", color="tab:orange", ms=6, ls="none",
                    label="object starts sliding in the fingers (world)" if i == 0 else None)
        if tr.get("t_end_s"):
            ax.axvline(tr["t_end_s"], color="tab:green", lw=1.0, alpha=0.7, label="in the bowl")
        ax.set_ylim(-0.02, 1.08)
        ax.set_ylabel("f")
        ax.grid(alpha=0.3)
        ax.set_title(f"{obj}, experienced operator, {'with' if k == 'on' else 'without'} partial autonomy "
                     f"({tr['label']})", fontsize=9)
        ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("time since the operator started [s, simulated]")
    fig.suptitle("SIMULATION (not the paper's measurement): haptic feedback during the grape manipulation", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
