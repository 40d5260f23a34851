"""`fastadapt horizon`: the horizon study of docs/RESULTS.md §13, resumable. Per seed it trains the
rollout-tuned model, its plan-blind twin and the direct model (each skipped where its output
exists), then writes that seed's cells (skipped likewise): one JSON per seed, committed."""

import json
from pathlib import Path

from models.files import SHIPPED, SHIPPED_OURS_WINDOW, SHIPPED_WINDOW
from models.horizon import Kinematics
from research.horizon import evaluation as ev
from research.horizon.problems import dataset, human_std
from research.horizon.training import rollout_tune, train_direct

# The rows of the table, in order: (name, what it is).
ROWS = {
    "zero_velocity": "the hand stays where it is",
    "constant_velocity": "the hand keeps its velocity",
    "constant_acceleration": "the hand keeps its acceleration",
    "ours": "ours (one-step), rolled out",
    "ours_window": "ours with the window, rolled out",
    "served": "the served window model (Reptile's, a person a bias), rolled out",
    "served_horizon": "the served model tuned on rollouts (a person: the served model's vector)",
    "plan_blind": "the same, tuned and rolled out holding the force measured at t",
    "direct": "one network, every step at once from the plan (population)",
}


def forecasters(kin: Kinematics, runs: Path, seed: int, base=SHIPPED_WINDOW) -> dict:
    hd = len(kin.hand_position)
    return {
        "zero_velocity": ev.Kinematic(0, kin, hd),
        "constant_velocity": ev.Kinematic(1, kin, hd),
        "constant_acceleration": ev.Kinematic(2, kin, hd),
        "ours": ev.Rolled(SHIPPED, kin),
        "ours_window": ev.Rolled(SHIPPED_OURS_WINDOW, kin),
        "served": ev.Rolled(base, kin),
        "served_horizon": ev.Rolled(runs / f"horizon_s{seed}", kin, vectors_from=base),
        "plan_blind": ev.Rolled(runs / f"plan_blind_s{seed}", kin, vectors_from=base, hold_force=True),
        "direct": ev.DirectModel(runs / f"direct_s{seed}"),
    }


def run(data, test, pairs, seeds, runs, cells_dir, steps: int, direct_steps: int, base=SHIPPED_WINDOW, log=print):
    runs, cells_dir = Path(runs), Path(cells_dir)
    runs.mkdir(parents=True, exist_ok=True)
    cells_dir.mkdir(parents=True, exist_ok=True)
    d, t, p = dataset(data), dataset(test), dataset(pairs)
    kin = Kinematics.from_dict(d.meta["kinematics"])
    unit = human_std(base)
    for seed in seeds:
        for name, hold in (("horizon", False), ("plan_blind", True)):
            if not (runs / f"{name}_s{seed}.json").exists():
                log(f"seed {seed}: training {name}")
                rollout_tune(base, d, steps, seed, runs / f"{name}_s{seed}", hold_force=hold, log=log)
        if not (runs / f"direct_s{seed}.json").exists():
            log(f"seed {seed}: training direct")
            train_direct(d, direct_steps, seed, runs / f"direct_s{seed}", log=log)
        out = cells_dir / f"s{seed}.json"
        if not out.exists():
            log(f"seed {seed}: evaluating")
            fs = forecasters(kin, runs, seed, base)
            c = ev.cells(fs, t, p, seed, unit)
            versions = {name: f.model.version for name, f in fs.items() if isinstance(f, ev.Rolled)}
            doc = {
                "seed": seed,
                "data": str(data),
                "test": str(test),
                "pairs": str(pairs),
                "steps": steps,
                "model_versions": versions,
                "cells": c,
            }
            out.write_text(json.dumps(doc, indent=1) + "\n")
            log(f"wrote {out}")
