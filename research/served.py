"""The choice of the served model (docs/RESULTS.md §12), from committed run outputs: the `cpu`
cross-validation of the candidates (`fastadapt evaluate --methods served --seeds 3`, its cells in
docs/served/cells/) and their learning curves on the unseen people, one run a seed
(docs/served/curves/s{seed}/), each paired person by person with today's served model (ours with the
window, docs/curves/evals/ours_window_{steps}.json) and with Reptile's weights unadapted."""

import json
from pathlib import Path

import numpy as np

from research.evaluation import LABELS

REFERENCE = "ours_window"
UNADAPTED = "reptile_window (unadapted)"  # Reptile's weights as they are: the row to beat


def _cells(cells_dir: Path) -> dict[str, dict[tuple, dict]]:
    out: dict[str, dict[tuple, dict]] = {}
    for p in sorted(cells_dir.glob("*.json")):
        c = json.loads(p.read_text())
        out.setdefault(c["method"], {})[c["fold"], c["seed"]] = c
    if "reptile_window" in out:  # the same cells read before adapting
        out[UNADAPTED] = {k: {**c, "per_user": c["per_user_unadapted"]} for k, c in out["reptile_window"].items()}
    return out


def _mean(c: dict) -> float:
    return float(np.mean(list(c["per_user"].values())))


def cross_validation(cells_dir: Path) -> dict:
    cells = _cells(cells_dir)
    ref, base = cells[REFERENCE], cells[UNADAPTED]
    rows = {}
    for m, cs in cells.items():
        keys = sorted(k for k in cs if k in ref)
        to_ref = np.array([_mean(cs[k]) / _mean(ref[k]) for k in keys])
        to_base = np.array([_mean(cs[k]) / _mean(base[k]) for k in keys])
        gains = [1 - c["per_user"][u] / c["per_user_unadapted"][u] for c in cs.values() if m != UNADAPTED
                 and "per_user_unadapted" in c for u in c["per_user"]]  # fmt: skip
        rows[m] = {
            "cells": len(keys),
            "ratio_to_served": [float(to_ref.mean()), float(to_ref.std(ddof=1)), float(to_ref.max())],
            "ratio_to_reptile_unadapted": [float(to_base.mean()), float(to_base.std(ddof=1))],
            "gain_of_adapting": [float(np.mean(gains)), float(np.std(gains, ddof=1))] if len(gains) > 1 else None,
            "per_cell_ratio_to_served": {f"f{f}s{s}": float(r) for (f, s), r in zip(keys, to_ref, strict=True)},
        }
    return rows


def curves(curves_dir: Path, reference_dir: Path, steps: int) -> dict:
    """Per seed at `steps` updates: each candidate's ratio to the served model per person."""
    served = json.loads((reference_dir / f"{REFERENCE}_{steps}.json").read_text())["per_user"]
    out = {}
    for seed_dir in sorted(curves_dir.glob("s*")):
        for p in sorted(seed_dir.glob(f"*_{steps}.json")):
            e = json.loads(p.read_text())
            seed = seed_dir.name
            for name, values in ((e["method"], e["per_user"]), (UNADAPTED, e["population_per_user"])):
                if name == UNADAPTED and e["method"] != "reptile_window":
                    continue
                r = np.array([values[u] / served[u] for u in served])
                gain = [1 - e["per_user"][u] / e["population_per_user"][u] for u in served]
                out.setdefault(name, {})[seed] = {
                    "ratio": [float(r.mean()), float(r.std(ddof=1))],
                    "people_below_1": int((r < 1).sum()),
                    "gain_of_adapting": float(np.mean(gain)) if name != UNADAPTED else None,
                }
    return out


NAMES = {
    UNADAPTED: "Reptile + window, unadapted",
    "reptile_window": "Reptile + window, every weight fine-tuned (not servable: a person would be every weight)",
    REFERENCE: "Ours + window (served today)",
}
ORDER = (REFERENCE, UNADAPTED, "reptile_window", "reptile_bias_window", "ours_from_reptile_window")


def _label(m: str) -> str:
    return NAMES.get(m) or LABELS.get(m, m).strip("*")


def _ordered(rows: dict) -> dict:
    return {m: rows[m] for m in sorted(rows, key=lambda m: ORDER.index(m) if m in ORDER else len(ORDER))}


def markdown(cv: dict, curve: dict, steps: int) -> str:
    lines = [
        "Cross-validated (`cpu`: 5 folds × 3 seeds, 2,000 meta-updates), each cell paired with ours + window "
        "(today's served model) and with Reptile unadapted on the same fold and seed:",
        "",
        "| candidate | cells | ratio to served | worst cell | ratio to Reptile unadapted | gain of adapting |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for m, r in _ordered(cv).items():
        a, sd, worst = r["ratio_to_served"]
        b, bsd = r["ratio_to_reptile_unadapted"]
        g = f"{r['gain_of_adapting'][0]:.1%} ± {r['gain_of_adapting'][1]:.1%}" if r["gain_of_adapting"] else "–"
        lines.append(f"| {_label(m)} | {r['cells']} | {a:.3f} ± {sd:.3f} | {worst:.3f} | {b:.3f} ± {bsd:.3f} | {g} |")
    if curve:
        seeds = sorted({s for v in curve.values() for s in v})
        lines += [
            "",
            f"On the 20 unseen people at {steps:,} meta-updates, one training run a seed, per person ratio to "
            "the served model (mean ± sd over people; people below 1 of 20):",
            "",
            "| candidate | " + " | ".join(f"seed {s[1:]}" for s in seeds) + " | gain of adapting |",
            "|---|" + "---:|" * (len(seeds) + 1),
        ]
        for m, by in _ordered(curve).items():
            cells = [
                f"{by[s]['ratio'][0]:.3f} ± {by[s]['ratio'][1]:.3f} ({by[s]['people_below_1']})" if s in by else "–"
                for s in seeds
            ]
            g = [by[s]["gain_of_adapting"] for s in seeds if s in by and by[s]["gain_of_adapting"] is not None]
            lines.append(f"| {_label(m)} | " + " | ".join(cells) + f" | {', '.join(f'{x:.1%}' for x in g) or '–'} |")
    return "\n".join(lines) + "\n"
