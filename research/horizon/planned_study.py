"""`fastadapt plan-forecaster`: the plan forecaster's study (docs/RESULTS.md §13), resumable. Per
seed: train (models/planned.py, research/horizon/planned.py), calibrate its regions on people
of their own, and write that seed's cells on the unseen people: the forecaster with each person's
own vector and with the population's, constant velocity beside them, and the region's coverage.
Each step is skipped where its output exists; the cells are committed."""

import json
from pathlib import Path

import numpy as np

from models.files import SHIPPED_WINDOW
from models.horizon import Kinematics
from research.data import Dataset
from research.horizon import evaluation as ev
from research.horizon.planned import calibrate, train_planned
from research.horizon.problems import ProblemSource, dataset, human_std, start_rows, support_split

COVERAGE_STEPS = (5, 10, 20, 50)


def region_cells(f: ev.Planned, plans: Dataset, seed: int) -> dict:
    """Per person: the region's coverage and mean radius (mm) at COVERAGE_STEPS, on the same
    problems and supports as `ev.cells`."""
    horizon = int(plans.meta["plans"]["horizon"])
    src = ProblemSource(plans, f.model.config.window)
    out = {}
    for u in plans.users:
        rng = np.random.default_rng([seed, int(u)])
        support, rest = support_split(plans, u, rng)
        delta, scale = f.person_and_scale(plans, support)
        pr = src.at(start_rows(plans, horizon, rest, first_only=True), horizon)
        dist = np.linalg.norm(f.forecast(pr, delta) - pr.truth, axis=-1)
        region = f.model.region(horizon, scale)
        cell = {"level": region["level"]}
        for s in COVERAGE_STEPS:
            cell[f"coverage{s}"] = float((dist[:, s - 1] <= region["radius"][s - 1]).mean())
            cell[f"radius{s}_mm"] = float(region["radius"][s - 1] * ev.MM)
        out[str(int(u))] = cell
    return out


def run(data, pairs, calibration, test, test_pairs, seeds, runs, cells_dir, steps: int, log=print, **train):
    runs, cells_dir = Path(runs), Path(cells_dir)
    runs.mkdir(parents=True, exist_ok=True)
    cells_dir.mkdir(parents=True, exist_ok=True)
    d, p, cal, t, tp = (dataset(f) for f in (data, pairs, calibration, test, test_pairs))
    kin = Kinematics.from_dict(d.meta["kinematics"])
    unit = human_std(SHIPPED_WINDOW)
    for seed in seeds:
        stem = runs / f"planned_s{seed}"
        if not stem.with_suffix(".json").exists():
            log(f"seed {seed}: training")
            train_planned(SHIPPED_WINDOW, d, p, steps, seed, stem, log=log, **train)
        if json.loads(stem.with_suffix(".json").read_text()).get("regions") is None:
            log(f"seed {seed}: calibrating")
            calibrate(stem, SHIPPED_WINDOW, cal, seed)
        out = cells_dir / f"s{seed}.json"
        if out.exists():
            continue
        log(f"seed {seed}: evaluating")
        forecasters = {
            "constant_velocity": ev.Kinematic(1, kin, len(kin.hand_position)),
            "planned": ev.Planned(stem, SHIPPED_WINDOW),
            "planned_population": ev.Planned(stem, SHIPPED_WINDOW, population=True),
        }
        cells = ev.cells(forecasters, t, tp, seed, unit)
        regions = region_cells(forecasters["planned"], t, seed)
        version = json.loads(stem.with_suffix(".json").read_text())["model_version"]
        doc = {
            "seed": seed,
            "model_version": version,
            "data": str(data),
            "pairs": str(pairs),
            "test": str(test),
            "test_pairs": str(test_pairs),
            "calibration": str(calibration),
            "steps": steps,
            "cells": cells,
            "regions": regions,
        }
        out.write_text(json.dumps(doc, indent=1) + "\n")
        log(f"wrote {out}")


# The candidates of the choice: updates, weight decay and the contrast loss's weight (the rest as
# train_planned's defaults).
CANDIDATES = (
    {"steps": 2000, "weight_decay": 0.0, "contrast_weight": 1.0},
    {"steps": 6000, "weight_decay": 0.0, "contrast_weight": 1.0},
    {"steps": 2000, "weight_decay": 0.05, "contrast_weight": 1.0},
    {"steps": 6000, "weight_decay": 0.05, "contrast_weight": 1.0},
    {"steps": 6000, "weight_decay": 0.05, "contrast_weight": 3.0},
    {"steps": 12000, "weight_decay": 0.05, "contrast_weight": 1.0},
)


def _name(c: dict) -> str:  # no dots: a stem's suffix would be read as a file type
    return f"choice_{c['steps']}_wd{round(c['weight_decay'] * 100)}_cw{round(c['contrast_weight'] * 10)}"


def choose(data, pairs, validation, validation_pairs, runs, out, log=print) -> dict:
    """Train each candidate on seed 0 and score it on people of their own (neither the training nor
    the unseen people of the table): the mean of contrast at 50 steps over the outcome gap and of
    FDE at 20 steps over constant velocity's, pooled over people. Writes `out` (committed)."""
    runs = Path(runs)
    d, p, v, vp = (dataset(f) for f in (data, pairs, validation, validation_pairs))
    kin = Kinematics.from_dict(d.meta["kinematics"])
    unit = human_std(SHIPPED_WINDOW)
    rows = []
    for c in CANDIDATES:
        stem = runs / _name(c)
        if not stem.with_suffix(".json").exists():
            train_planned(
                SHIPPED_WINDOW,
                d,
                p,
                c["steps"],
                0,
                stem,
                weight_decay=c["weight_decay"],
                contrast_weight=c["contrast_weight"],
                log=log,
            )
        f = {
            "constant_velocity": ev.Kinematic(1, kin, len(kin.hand_position)),
            "planned": ev.Planned(stem, SHIPPED_WINDOW),
        }
        cells = ev.cells(f, v, vp, 0, unit)
        mean = {
            k: float(np.mean([x[k] for x in cells["planned"].values()]))
            for k in ("fde5_mm", "fde20_mm", "contrast50_mm", "outcome_gap50_mm")
        }
        cv20 = float(np.mean([x["fde20_mm"] for x in cells["constant_velocity"].values()]))
        row = {
            **c,
            **mean,
            "contrast_over_gap": mean["contrast50_mm"] / mean["outcome_gap50_mm"],
            "fde20_over_cv": mean["fde20_mm"] / cv20,
        }
        row["score"] = (row["contrast_over_gap"] + row["fde20_over_cv"]) / 2
        rows.append(row)
        log(json.dumps(row))
    best = min(rows, key=lambda r: r["score"])
    doc = {
        "data": str(data),
        "pairs": str(pairs),
        "validation": str(validation),
        "validation_pairs": str(validation_pairs),
        "candidates": rows,
        "chosen": {k: best[k] for k in ("steps", "weight_decay", "contrast_weight")},
    }
    Path(out).write_text(json.dumps(doc, indent=1) + "\n")
    return doc
