"""The choice of reptile_bias's adaptation (config.py, BIAS_LR) on training users only: Reptile
with the window trained on users 0-16 of the default population (2,000 meta-updates, seed 0), each
rate and step count of SGD on the person's bias evaluated on users 17-19 (support and query from
different trials, three draws a person), beside fine-tuning every weight as Reptile evaluates.

    python -m research.bias_choice --data data/default.npz --out docs/bias_choice.json

With `--work` holding a `reptile_window` checkpoint of users 0-16 already (e.g. the 20,000-update
one of `fastadapt curves`), that one is read instead of training one:

    python -m research.bias_choice --work runs/bias_choice_20k --out docs/bias_choice_20k.json
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from models import checkpoint
from research.data import load_npz
from research.methods import make
from research.protocol import evaluate_users
from research.sampling import UserBatches
from research.training import train

TRAIN, VAL = list(range(17)), [17, 18, 19]
RATES, STEPS = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0), (5, 20, 50)


def choose(data: str, work: Path, steps: int = 2000) -> dict:
    torch.set_num_threads(1)
    d = load_npz(data)
    stem = work / "reptile_window"
    if stem.with_suffix(".json").exists():  # its own count of meta-updates, not the one it would train
        net, norm, _, info = checkpoint.load(stem)
        steps = info.get("training", {}).get("steps", steps)
    else:
        users = d.of_users(TRAIN)
        net, norm, _, version = train(users, make("reptile_window"), steps, seed=0, progress=False, out=stem)
        info = {"model_version": version}
    batches = UserBatches(d.of_users(VAL), norm, net.config.window)

    def score(method) -> dict:
        r = evaluate_users(method, net, norm, batches, VAL, np.random.default_rng(1), repeats=3)
        return {"adapted_mse": r["adapted_mse"], "population_mse": r["population_mse"]}

    rows = [
        {"steps": n, "lr": lr, **score(make("reptile_bias_window", inner_lr=lr, inner_steps=n, decay=1.0))}
        for n in STEPS
        for lr in RATES
    ]
    return {
        "train_users": "0-16", "val_users": VAL, "meta_updates": steps, "data": data,
        "checkpoint": str(stem), "model_version": info.get("model_version"),
        "bias": rows, "every_weight": score(make("reptile_window")),
    }  # fmt: skip


def markdown(c: dict) -> str:
    lines = ["| SGD steps | rate | adapted MSE | gain over unadapted |", "|---:|---:|---:|---:|"]
    gain = lambda r: f"{r['adapted_mse']:.3e} | {1 - r['adapted_mse'] / r['population_mse']:.1%} |"  # noqa: E731
    lines += [f"| {r['steps']} | {r['lr']:g} | {gain(r)}" for r in c["bias"]]
    lines.append(f"| every weight, 5 | 0.01 | {gain(c['every_weight'])}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/default.npz")
    ap.add_argument("--work", default="runs/bias_choice")
    ap.add_argument("--out", default="docs/bias_choice.json")
    a = ap.parse_args()
    result = choose(a.data, Path(a.work))
    Path(a.out).write_text(json.dumps(result, indent=1))
    print(markdown(result))
