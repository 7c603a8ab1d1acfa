"""The experiment's report: Table I rows (mean and sample std per object, group and PA), CSV / JSON, text.

Every output carries :data:`~.protocol.SIM_NOTE`: the numbers are a simulation's, the paper's are
listed beside them for comparison only.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from t2h.services.sim import objects

from .protocol import LABELS, PAPER_TABLE, SIM_NOTE
from .recorder import RunResult


def _ms(values: list[float]) -> tuple[float, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def aggregate(results: list[RunResult]) -> list[dict]:
    """One row per (object, group, PA): mean and sample std over the successful runs."""
    rows = []
    cells: dict[tuple[str, str, bool], list[RunResult]] = {}
    for r in results:
        cells.setdefault((r.spec.object, r.spec.group, r.spec.pa), []).append(r)
    order = {n: i for i, n in enumerate(objects.NAMES)}
    for (obj, group, pa), rs in sorted(cells.items(), key=lambda kv: (order[kv[0][0]], kv[0][1], kv[0][2])):
        ok = [r for r in rs if r.success]
        dur = _ms([r.duration_s for r in ok])
        mo = _ms([r.min_opening_m * 100 for r in ok if r.min_opening_m is not None])
        sl = _ms([float(r.slips) for r in ok]) if pa else None
        paper = PAPER_TABLE[obj][group]["on" if pa else "off"]
        rows.append({
            "object": obj, "group": group, "pa": pa, "runs": len(rs), "successful": len(ok),
            "profiles": sorted({r.spec.profile for r in rs}),
            "duration_s_mean": _r(dur, 0, 1), "duration_s_std": _r(dur, 1, 1),
            "min_opening_cm_mean": _r(mo, 0, 2), "min_opening_cm_std": _r(mo, 1, 2),
            "slips_mean": _r(sl, 0, 1), "slips_std": _r(sl, 1, 1),
            "drops_total": sum(r.drops for r in rs), "damaged_runs": sum(int(r.damaged) for r in rs),
            "regrips_total": sum(int(r.operator.get("regrips", 0)) for r in rs),
            "paper_duration_s_mean": paper["duration_s"][0], "paper_duration_s_std": paper["duration_s"][1],
            "paper_min_opening_cm_mean": paper["min_opening_cm"][0], "paper_min_opening_cm_std": paper["min_opening_cm"][1],
            "paper_slips_mean": paper["slips"][0] if paper["slips"] else None,
            "paper_slips_std": paper["slips"][1] if paper["slips"] else None,
        })
    return rows


def _r(ms: tuple[float, float] | None, i: int, nd: int) -> float | None:
    return None if ms is None else round(ms[i], nd)


CSV_FIELDS = ["object", "group", "pa", "runs", "successful", "duration_s_mean", "duration_s_std",
              "min_opening_cm_mean", "min_opening_cm_std", "slips_mean", "slips_std", "drops_total", "damaged_runs",
              "regrips_total", "paper_duration_s_mean", "paper_duration_s_std", "paper_min_opening_cm_mean",
              "paper_min_opening_cm_std", "paper_slips_mean", "paper_slips_std"]


def write_outputs(out: Path, rows: list[dict], results: list[RunResult], meta: dict) -> dict[str, Path]:
    """``table.csv`` (plain CSV, one header line: any reader takes it as is), ``table.json`` (the same
    rows with the note and the run's meta), ``table.txt`` (the printed table, note included),
    ``runs.json`` (every run)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "table.csv", "json": out / "table.json", "txt": out / "table.txt", "runs": out / "runs.json"}
    with open(paths["csv"], "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_FIELDS})
    paths["json"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "csv_columns": CSV_FIELDS, "table": rows},
                                        indent=1) + "\n")
    paths["txt"].write_text(format_table(rows) + "\n")
    paths["runs"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "runs": [r.row() for r in results]},
                                        indent=1, default=str) + "\n")
    return paths


def cell(mean: float | None, std: float | None, n: int, nd: int) -> str:
    """``mean ± std`` over ``n`` values; the mean alone for one value (no spread to show); '-' for none."""
    if mean is None or n == 0:
        return "-"
    if n == 1 or std is None:
        return f"{mean:.{nd}f}"
    return f"{mean:.{nd}f} ± {std:.{nd}f}"


#: Width of one value column of the text table (its lines stay within 100 columns).
COLW = 16
GROUPS = (("experienced", "Experienced user"), ("non-experienced", "Non-experienced users"))
COLUMNS = (("duration_s", False, 1), ("duration_s", True, 1), ("min_opening_cm", False, 2),
           ("min_opening_cm", True, 2), ("slips", True, 1))


def format_table(rows: list[dict]) -> str:
    """Table I's content in 100 columns: one block per operator group (experienced, then
    non-experienced), each object a 'sim' line (ours) and a 'paper' line (Table I); duration and
    minimum opening with PA off and on, #slip with PA on (the paper records it only with PA).
    The CSV and JSON have every column (drops, damage, regrips, the paper's spreads)."""
    import textwrap

    by = {(r["object"], r["group"], r["pa"]): r for r in rows}
    objs = [o for o in objects.NAMES if any(k[0] == o for k in by)]
    # the note one clause a line (each within 100 columns, "NOT the paper's measurements" unbroken)
    note = SIM_NOTE.replace("; ", ";\n").replace(". ", ".\n").splitlines()
    lines = [w for part in note for w in textwrap.wrap(part, 100)] + [""]
    head1 = f"{'':15}{'Duration [s]':^{2 * COLW}}{'Min. opening [cm]':^{2 * COLW}}{'#slip':^{COLW}}"
    head2 = f"{'Object':15}" + "".join(f"{h:^{COLW}}" for h in ("PA off", "PA on", "PA off", "PA on", "PA on"))
    for group, title in GROUPS:
        if not any(k[1] == group for k in by):
            continue
        lines += [title, head1.rstrip(), head2.rstrip(), "-" * len(head2)]
        for o in objs:
            sim, paper = [], []
            for metric, pa, nd in COLUMNS:
                r = by.get((o, group, pa))
                if r is None:
                    sim.append("")
                else:
                    n = r["successful"]
                    txt = cell(r[f"{metric}_mean"], r[f"{metric}_std"], n, nd)
                    if metric == "duration_s" and n < r["runs"]:
                        txt += f" ({n}/{r['runs']})"
                    sim.append(txt)
                v = PAPER_TABLE[o][group]["on" if pa else "off"][metric]
                paper.append(f"{v[0]:.{nd}f} ± {v[1]:.{nd}f}" if v else "-")
            lines.append((f"{LABELS[o] + ' (sim)':15}" + "".join(f"{c:^{COLW}}" for c in sim)).rstrip())
            lines.append((f"{'  (paper)':15}" + "".join(f"{c:^{COLW}}" for c in paper)).rstrip())
        lines.append("")
    lines.append("sim: mean ± sample std over the successful runs (one run: its value); (k/n) = k of n runs "
                 "completed.")
    lines.append("paper: Table I, mean ± std. #slip is recorded only with PA, as in the paper.")
    return "\n".join(lines)
