"""The horizon tables of docs/RESULTS.md §13 from the committed cells (one JSON a seed in
docs/horizon/cells/exact/ and docs/horizon/cells/device/): per seed, the mean over people of each
metric; then the mean ± SD over seeds. Ratios are paired per person (each person's error over
constant velocity's on the same problems)."""

import json
from pathlib import Path

import numpy as np

from research.horizon.study import ROWS

STEPS = (5, 10, 20, 50)
MM = tuple(f"{k}{s}_mm" for k in ("ade", "fde") for s in STEPS)
NORMALIZED = tuple(f"{k}{s}" for k in ("ade", "fde") for s in STEPS)
REFERENCE, AWARE, BLIND = "constant_velocity", "served_horizon", "plan_blind"


def load(cells_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(cells_dir).glob("s*.json"))]


def _mean(cells: dict, key: str) -> float:
    return float(np.mean([c[key] for c in cells.values()]))


def _ratio(cells: dict, ref: dict, key: str) -> float:
    return float(np.mean([cells[u][key] / ref[u][key] for u in cells]))


def summary(runs: list[dict]) -> dict:
    """{method: {metric: (mean, sd) over seeds}} and the per-seed goal numbers."""
    out = {}
    for m in ROWS:
        keys = (*MM, *NORMALIZED, "contrast20_mm", "contrast50_mm")
        per_seed = {k: [_mean(r["cells"][m], k) for r in runs] for k in keys}
        per_seed["fde20_to_cv"] = [_ratio(r["cells"][m], r["cells"][REFERENCE], "fde20_mm") for r in runs]
        out[m] = {k: (float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0) for k, v in per_seed.items()}
    goals = {
        "seeds": [r["seed"] for r in runs],
        "fde20_to_cv": [_ratio(r["cells"][AWARE], r["cells"][REFERENCE], "fde20_mm") for r in runs],
        "contrast50_aware": [_mean(r["cells"][AWARE], "contrast50_mm") for r in runs],
        "contrast50_blind": [_mean(r["cells"][BLIND], "contrast50_mm") for r in runs],
        "outcome_gap50": [_mean(r["cells"][AWARE], "outcome_gap50_mm") for r in runs],
        "people": len(runs[0]["cells"][AWARE]),
        "problems": sum(c["problems"] for c in runs[0]["cells"][AWARE].values()),
        "pairs": sum(c["pairs"] for c in runs[0]["cells"][AWARE].values()),
    }
    return {"rows": out, "goals": goals}


def _cell(v: tuple[float, float], digits: int = 2) -> str:
    return f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"


def markdown(cells_dir: Path) -> str:
    s = summary(load(cells_dir))
    g = s["goals"]
    steps = [f"ADE {n}" for n in STEPS] + [f"FDE {n}" for n in STEPS]
    lines = [
        "| forecaster, millimetres | "
        + " | ".join(steps)
        + " | FDE 20 / const. velocity | contrast 20 | contrast 50 |\n"
    ]
    lines.append("|" + "---|" * 12 + "\n")
    for m, what in ROWS.items():
        r = s["rows"][m]
        cells = [_cell(r[k]) for k in MM] + [
            _cell(r["fde20_to_cv"], 3),
            _cell(r["contrast20_mm"]),
            _cell(r["contrast50_mm"]),
        ]
        lines.append(f"| `{m}`: {what} | " + " | ".join(cells) + " |\n")
    lines.append("\n| forecaster, the paper's units | " + " | ".join(steps) + " |\n")
    lines.append("|" + "---|" * 9 + "\n")
    for m in ROWS:
        lines.append(f"| `{m}` | " + " | ".join(_cell(s["rows"][m][k], 3) for k in NORMALIZED) + " |\n")
    seeds = ", ".join(str(x) for x in g["seeds"])
    ratio = " / ".join(f"{x:.3f}" for x in g["fde20_to_cv"])
    aware = " / ".join(f"{x:.2f}" for x in g["contrast50_aware"])
    blind = " / ".join(f"{x:.2f}" for x in g["contrast50_blind"])
    gap = " / ".join(f"{x:.2f}" for x in g["outcome_gap50"])
    lines.append(
        f"\nThe paper's units: the hand's distance over the training people's SD of its position. Mean ± SD over "
        f"seeds {seeds}, each seed the mean over {g['people']} people ({g['problems']} segments, {g['pairs']} pairs "
        f"a seed). Per seed, `{AWARE}`'s FDE at 20 steps over constant velocity's, paired per person: {ratio}; its "
        f"contrast error at 50 steps {aware} mm against {blind} mm for `{BLIND}`; the two plans' outcomes lie {gap} mm "
        "apart at 50 steps (the contrast error of a forecaster that gives both twins one forecast).\n"
    )
    return "".join(lines)
