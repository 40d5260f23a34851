"""The plan forecaster's table of docs/RESULTS.md §13 from its committed cells
(docs/horizon/cells/planned_*/s*.json), beside the rows of the same seeds, people, supports and
problems in the horizon study's cells (docs/horizon/cells/exact|device/s*.json): the draws are
seeded alike, so every ratio is paired per person. Per seed the mean over people; then the mean ±
SD over seeds; the goals of issue 42 per seed."""

import json
from pathlib import Path

import numpy as np

from research.horizon.planned_study import COVERAGE_STEPS

ROWS = {
    "constant_velocity": "the hand keeps its velocity",
    "served": "the served window model rolled out",
    "served_horizon": "the served model tuned on rollouts",
    "planned": "the plan forecaster, each person's own vector",
    "planned_population": "the same, the population's vector (δ = 0) for everyone",
}
KEYS = ("fde5_mm", "fde20_mm", "fde50_mm", "contrast50_mm")


def _seeds(planned_dir: Path, study_dir: Path) -> list[dict]:
    """Per seed: {method: {person: cell}} from both files."""
    out = []
    for p in sorted(Path(planned_dir).glob("s*.json")):
        doc = json.loads(p.read_text())
        other = json.loads((Path(study_dir) / p.name).read_text())["cells"]
        cells = {**{m: other[m] for m in ("served", "served_horizon")}, **doc["cells"]}
        out.append(
            {"seed": doc["seed"], "model_version": doc["model_version"], "cells": cells, "regions": doc["regions"]}
        )
    return out


def _mean(cells: dict, key: str) -> float:
    return float(np.mean([c[key] for c in cells.values()]))


def _paired(cells: dict, ref: dict, key: str, ref_key: str | None = None) -> float:
    return float(np.mean([cells[u][key] / ref[u][ref_key or key] for u in cells]))


def goals(seed: dict) -> dict:
    c = seed["cells"]
    own, pop, cv = c["planned"], c["planned_population"], c["constant_velocity"]
    r = seed["regions"]
    coverage = {s: float(np.mean([r[u][f"coverage{s}"] for u in r])) for s in COVERAGE_STEPS}
    return {
        "contrast_over_gap": _mean(own, "contrast50_mm") / _mean(own, "outcome_gap50_mm"),
        "people_over_gap": sum(x["contrast50_mm"] >= x["outcome_gap50_mm"] for x in own.values()),
        "people": len(own),
        "fde20_over_cv": _paired(own, cv, "fde20_mm"),
        "fde5": _mean(own, "fde5_mm"),
        "fde5_served": _mean(c["served"], "fde5_mm"),
        "own_over_population": _mean(own, "contrast50_mm") / _mean(pop, "contrast50_mm"),
        "fde20_own_over_population": _paired(own, pop, "fde20_mm"),
        "coverage": coverage,
        "coverage_people": (min(min(x[f"coverage{s}"] for s in COVERAGE_STEPS) for x in r.values()),
                            max(max(x[f"coverage{s}"] for s in COVERAGE_STEPS) for x in r.values())),
        "radius_mm": {s: float(np.mean([r[u][f"radius{s}_mm"] for u in r])) for s in COVERAGE_STEPS},
        "fde_mm": {s: _mean(own, f"fde{s}_mm") for s in COVERAGE_STEPS},
    }  # fmt: skip


def _cell(v: list[float], digits: int = 2) -> str:
    return f"{np.mean(v):.{digits}f} ± {np.std(v, ddof=1) if len(v) > 1 else 0.0:.{digits}f}"


def markdown(planned_dir: Path, study_dir: Path) -> str:
    seeds = _seeds(planned_dir, study_dir)
    head = "| forecaster, millimetres | FDE 5 | FDE 20 | FDE 50 | contrast 50 | FDE 20 / const. velocity |\n"
    lines = [head, "|---|---:|---:|---:|---:|---:|\n"]
    for m, what in ROWS.items():
        cells = [_cell([_mean(s["cells"][m], k) for s in seeds]) for k in KEYS]
        cells.append(_cell([_paired(s["cells"][m], s["cells"]["constant_velocity"], "fde20_mm") for s in seeds], 3))
        lines.append(f"| `{m}`: {what} | " + " | ".join(cells) + " |\n")
    g = [goals(s) for s in seeds]

    def per_seed(f, digits=3) -> str:
        return " / ".join(f"{f(x):.{digits}f}" for x in g)

    cover = ", ".join(f"{s}: {per_seed(lambda x, s=s: x['coverage'][s])}" for s in COVERAGE_STEPS)
    radius = ", ".join(
        f"{s}: {np.mean([x['radius_mm'][s] for x in g]):.2f} mm (FDE {np.mean([x['fde_mm'][s] for x in g]):.2f})"
        for s in COVERAGE_STEPS
    )
    versions = ", ".join(f"s{s['seed']} `{s['model_version']}`" for s in seeds)
    lines.append(
        f"\nMean ± SD over seeds {', '.join(str(s['seed']) for s in seeds)} (models {versions}), each the mean over "
        f"{g[0]['people']} people. Per seed ({' / '.join(str(s['seed']) for s in seeds)}):\n\n"
        f"- contrast error at 50 steps over the outcome gap: {per_seed(lambda x: x['contrast_over_gap'])}; people "
        f"whose contrast error reaches their own gap: {per_seed(lambda x: x['people_over_gap'], 0)} "
        f"of {g[0]['people']}\n"
        f"- FDE at 20 steps over constant velocity's, paired per person: {per_seed(lambda x: x['fde20_over_cv'])}; "
        f"FDE at 5 steps {per_seed(lambda x: x['fde5'])} mm against the served window model rolled out "
        f"{per_seed(lambda x: x['fde5_served'])} mm\n"
        "- the person's own vector over the population's: contrast error "
        f"{per_seed(lambda x: x['own_over_population'])}, "
        f"FDE at 20 steps (paired) {per_seed(lambda x: x['fde20_own_over_population'])}\n"
        f"- the 90 % region's coverage at step {cover}; lowest and highest person at any of these steps: "
        f"{per_seed(lambda x: x['coverage_people'][0])} and {per_seed(lambda x: x['coverage_people'][1])}\n"
        f"- its mean radius at step {radius}\n"
    )
    return "".join(lines)


def choice_markdown(path: Path) -> str:
    doc = json.loads(Path(path).read_text())
    lines = [
        "| updates | weight decay | contrast weight | FDE 5 mm | FDE 20 / const. velocity | contrast 50 / gap "
        "| score |\n",
        "|---:|---:|---:|---:|---:|---:|---:|\n",
    ]
    chosen = doc["chosen"]
    for r in doc["candidates"]:
        mark = " (chosen)" if all(r[k] == v for k, v in chosen.items()) else ""
        lines.append(
            f"| {r['steps']}{mark} | {r['weight_decay']:g} | {r['contrast_weight']:g} | {r['fde5_mm']:.3f} | "
            f"{r['fde20_over_cv']:.3f} | {r['contrast_over_gap']:.3f} | {r['score']:.4f} |\n"
        )
    return "".join(lines)
