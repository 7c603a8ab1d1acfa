"""The benchmarks' printed table and plots (matplotlib, from the ``plot`` extra; skipped without it)."""
from __future__ import annotations

from pathlib import Path


def table(rows: list[tuple[str, str, str]]) -> str:
    w0 = max((len(r[0]) for r in rows), default=10)
    w1 = max((len(r[1]) for r in rows), default=10)
    lines = [f"{'what'.ljust(w0)}  {'measured'.ljust(w1)}  baseline / detail", "-" * (w0 + w1 + 40)]
    lines += [f"{a.ljust(w0)}  {b.ljust(w1)}  {c}" for a, b, c in rows]
    return "\n".join(lines)


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot_scaling(res: dict, path: Path, machine: str) -> Path | None:
    """Latency (p50, p99) and drops against the number of sensors (QVGA 60 Hz, one haptics process)."""
    plt = _plt()
    if plt is None:
        return None
    pts = sorted((r["sensors"], r) for label, r in res["configs"].items()
                 if "QVGA" in label and "haptics" not in label and not r.get("error"))
    if not pts:
        return None
    n = [p[0] for p in pts]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(n, [p[1]["latency_ms"].get("p50") for p in pts], "o-", label="frame -> feedback p50")
    ax.plot(n, [p[1]["latency_ms"].get("p99") for p in pts], "s--", label="p99")
    ax.set_xlabel("simulated DIGITs (QVGA 60 Hz), one haptics process")
    ax.set_ylabel("latency [ms]")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    ax2.bar(n, [100 * (p[1].get("drops") or 0) for p in pts], width=1.2, alpha=0.25, color="tab:red", label="drops")
    ax2.set_ylabel("frames dropped [%]")
    split = res["configs"].get("32 QVGA 60 Hz, 2 haptics")
    if split and not split.get("error"):
        ax.plot([32], [split["latency_ms"].get("p50")], "D", color="tab:green", label="32, two haptics processes (p50)")
    lines = ax.get_legend_handles_labels()
    bars = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + bars[0], lines[1] + bars[1], loc="upper left", fontsize=8)
    ax.set_title(f"t2h bench scaling ({machine})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_hostile(res: dict, path: Path, machine: str) -> Path | None:
    """Resident memory of every service through the garbage flood and the JPEG bomb."""
    plt = _plt()
    if plt is None or not res.get("samples"):
        return None
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    t = [s["t"] for s in res["samples"]]
    for name in [k for k in res["samples"][0] if k != "t"]:
        ax.plot(t, [s[name] for s in res["samples"]], label=name)
    for t0, t1, kind in res["phases"]:
        ax.axvspan(t0, t1, color="tab:red" if kind == "flood" else "tab:purple", alpha=0.12)
    ax.set_xlabel("time [s] (red: garbage flood on every key; purple: JPEG bomb)")
    ax.set_ylabel("private resident memory (RssAnon) [MB]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(f"t2h bench hostile: {res['flood_sent']['payloads']} payloads, {res['flood_sent']['mb']} MB "
                 f"({machine})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_latency(res: dict, path: Path, machine: str) -> Path | None:
    """Each end-to-end path beside its bare-transport floor (p50 and p99)."""
    plt = _plt()
    if plt is None:
        return None
    paths = list(res["summary"])
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    x = range(len(paths))
    for i, (who, off) in enumerate((("ours", -0.2), ("floor", 0.2))):
        p50 = [res["summary"][p][who].get("p50") or 0 for p in paths]
        p99 = [res["summary"][p][who].get("p99") or 0 for p in paths]
        ax.bar([xi + off for xi in x], p99, width=0.38, alpha=0.35, color=f"C{i}")
        ax.bar([xi + off for xi in x], p50, width=0.38, color=f"C{i}", label=f"{who} (p50 solid, p99 light)")
    ax.set_xticks(list(x), [p.replace("_", " ") for p in paths], fontsize=8)
    ax.set_ylabel("latency [ms]")
    ax.legend(fontsize=8)
    ax.set_title(f"t2h bench latency ({machine})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
