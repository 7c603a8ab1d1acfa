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
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "table.csv", "json": out / "table.json", "runs": out / "runs.json"}
    with open(paths["csv"], "w", newline="") as fh:
        fh.write(f"# {SIM_NOTE}\n")
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_FIELDS})
    paths["json"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "table": rows}, indent=1) + "\n")
    paths["runs"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "runs": [r.row() for r in results]},
                                        indent=1, default=str) + "\n")
    return paths


def _pm(m, s, nd=1) -> str:
    if m is None:
        return "-"
    return f"{m:.{nd}f} ± {s:.{nd}f}"


def format_table(rows: list[dict]) -> str:
    """Table I's layout: per object, experienced | non-experienced; duration, min opening, #slip; PA off/on.
    Each object has a 'sim' line (ours) and a 'paper' line (Table I)."""
    by = {(r["object"], r["group"], r["pa"]): r for r in rows}
    objs = [o for o in objects.NAMES if any(k[0] == o for k in by)]
    colw = 14
    head1 = f"{'':16}|{'Experienced user':^{6 * colw}}||{'Non-experienced users':^{6 * colw}}|"
    sub = "".join(f"{h:^{2 * colw}}" for h in ("Duration [s]", "Min. opening [cm]", "#slip"))
    head2 = f"{'':16}|{sub}||{sub}|"
    pa = "".join(f"{h:^{colw}}" for h in ("PA off", "PA on") * 3)
    head3 = f"{'Object':16}|{pa}||{pa}|"
    lines = [SIM_NOTE, "", head1, head2, head3, "-" * len(head3)]
    for o in objs:
        for src in ("sim", "paper"):
            cells = []
            for group in ("experienced", "non-experienced"):
                for metric, nd in (("duration_s", 1), ("min_opening_cm", 2), ("slips", 1)):
                    for p in (False, True):
                        r = by.get((o, group, p))
                        if metric == "slips" and not p:
                            cells.append("N.A.")
                            continue
                        if src == "paper":
                            v = PAPER_TABLE[o][group]["on" if p else "off"][metric]
                            cells.append(_pm(v[0], v[1], nd) if v else "-")
                            continue
                        if r is None:
                            cells.append("")
                            continue
                        m, s = r[f"{metric}_mean"], r[f"{metric}_std"]
                        txt = _pm(m, s, nd)
                        if src == "sim" and metric == "duration_s" and r["successful"] < r["runs"]:
                            txt += f" ({r['successful']}/{r['runs']})"
                        cells.append(txt)
            left = "".join(f"{c:^{colw}}" for c in cells[:6])
            right = "".join(f"{c:^{colw}}" for c in cells[6:])
            name = f"{LABELS[o]} ({src})" if src == "sim" else "  (paper)"
            lines.append(f"{name:16}|{left}||{right}|")
        lines.append("-" * len(head3))
    lines.append("mean ± sample std over the successful runs; (k/n) = k of n runs completed; #slip is only "
                 "recorded with PA, as in the paper.")
    return "\n".join(lines)
