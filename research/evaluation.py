"""Cross-validated comparison of every method (the paper's Table I, §IV-B).

Folds over users; for each (method, fold, seed) cell a model is trained on the fold's training
users and evaluated on its test users, support and query from different episodes. Each finished
cell is a JSON file, so an interrupted run resumes where it stopped.
"""

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from models import checkpoint
from models.metrics import zero_velocity_mse
from models.normalization import Normalizer
from research.data import Dataset, load_npz
from research.executors import Cell, run
from research.methods import METHODS, REFERENCE_ROWS, WINDOWED, make, trained_as
from research.protocol import evaluate_users
from research.sampling import UserBatches
from research.training import train

# The paper's Table I (MSE, normalized units), for the ratio column.
PAPER_MSE = {
    "zero_velocity": 3.127e-3,
    "supervised_fixed": 1.295e-5,
    "supervised_finetuned": 1.268e-5,
    "maml": 1.194e-5,
    "reptile": 1.175e-5,
    "maml_mrn": 1.188e-5,
    "anil": 1.221e-5,
    "cavia": 1.115e-5,
    "ours_no_ue_init": 1.064e-5,
    "ours_no_bias_reduction": 1.090e-5,
    "ours": 1.045e-5,
}
LABELS = {
    "zero_velocity": "Zero-velocity",
    "supervised_fixed": "Supervised, fixed",
    "supervised_finetuned": "Supervised, fine-tuned",
    "maml": "MAML",
    "reptile": "Reptile",
    "maml_mrn": "MAML + MRN (PAML)",
    "anil": "ANIL",
    "cavia": "CAVIA",
    "ours_no_ue_init": "Ours w/o UE initialization",
    "ours_no_bias_reduction": "Ours w/o UE bias reduction",
    "ours": "**Ours**",
    "ours_window": "Ours + window (not in the paper)",
    "maml_at_training_rate": "MAML, evaluated at its training inner rate",
    "maml_at_training_rate_window": "MAML + window, evaluated at its training inner rate",
    "reptile_bias_window": "Reptile + window, a person's 128-float bias adapted",
    "ours_from_reptile_window": "Ours + window, started as Reptile",
    "oracle": "Oracle (true user parameters)",
    "noise_floor": "Simulator noise floor",
}
LABELS |= {f"{m}{WINDOWED}": f"{LABELS[m].strip('*')} + window" for m in PAPER_MSE if f"{m}{WINDOWED}" not in LABELS}
# Trained once, evaluated as several rows.
SHARED_TRAINING = {name for name, m in METHODS.items() if m.checkpoint_of}
# Reused by the data-needs sweep and Fig. 5, and by the rows evaluated from another's training.
KEEP_CHECKPOINTS = {"ours", "cavia", "supervised_fixed", "reptile_window"}


@dataclass
class Protocol:
    folds: int = 5
    steps: int = 2000
    seeds: int = 1
    repeats: int = 3  # support/query draws per test user
    n_support: int = 1000
    n_query: int = 1000
    hidden: int = 128
    jobs: int = 2
    device: str = "cpu"  # "cuda" where a GPU is lent (the `paper` configuration's budget)


PRESETS = {
    "cpu": Protocol(),
    "paper": Protocol(steps=500_000, seeds=3, repeats=5, jobs=1),
    "test": Protocol(folds=2, steps=20, repeats=1, n_support=200, n_query=200, hidden=32, jobs=1),
}


def folds_of(users: np.ndarray, n_folds: int) -> list[np.ndarray]:
    """Deterministic split of the users into n_folds test groups."""
    return [np.sort(f) for f in np.array_split(np.random.default_rng(0).permutation(np.sort(users)), n_folds)]


def cell_path(out: Path, method: str, fold: int, seed: int) -> Path:
    return out / "cells" / f"{method}_f{fold}_s{seed}.json"


def checkpoint_stem(out: Path, method: str, fold: int, seed: int) -> Path:
    """Where a cell's trained model is kept (for the methods in KEEP_CHECKPOINTS)."""
    return out / "checkpoints" / f"{trained_as(method)}_f{fold}_s{seed}"


def run_cell(
    data_path: str, out: str, method: str, fold: int, seed: int, proto: Protocol, data_name: str | None = None
) -> dict:
    """One cell of the table, written to `out`; `data_name` is what its checkpoint records as its
    data (default `data_path`; an executor may run it on a copy elsewhere)."""
    torch.set_num_threads(1)
    out = Path(out)
    d = load_npz(data_path)
    test = folds_of(d.users, proto.folds)[fold]
    train_users = np.setdiff1d(d.users, test)
    t0 = time.perf_counter()
    rng = np.random.default_rng(1000 * fold + seed)
    if method in REFERENCE_ROWS:
        norm = Normalizer.fit(d.of_users(train_users))
        rows = reference_rows(d, norm, test, method, rng, proto)
    else:
        m = make(method)
        stem = checkpoint_stem(out, method, fold, seed)
        if stem.with_suffix(".json").exists():
            net, norm, _, _ = checkpoint.load(stem)
            net.to(proto.device)
        else:
            keep = stem if trained_as(method) in KEEP_CHECKPOINTS else None
            net, norm, _, _ = train(
                d.of_users(train_users),
                make(trained_as(method), hidden=proto.hidden),
                proto.steps,
                seed=seed,
                out=keep,
                progress=False,
                data_name=data_name or data_path,
                device=proto.device,
            )
        data = UserBatches(d.of_users(test), norm, net.config.window, proto.device)
        m.prepare(data)
        res = evaluate_users(m, net, norm, data, test, rng, proto.n_support, proto.n_query, proto.repeats)
        rows = {r["user"]: r["adapted_mse"] for r in res["per_user"]}
        # The same model unadapted (φ = 0, or the meta-learned weights as they are): what adapting gains.
        unadapted = {str(r["user"]): r["population_mse"] for r in res["per_user"]}
    cell = {
        "method": method,
        "fold": fold,
        "seed": seed,
        "test_users": test.tolist(),
        "per_user": {str(k): v for k, v in rows.items()},
        **({"per_user_unadapted": unadapted} if method not in REFERENCE_ROWS and METHODS[method].adapts else {}),
        "mse": float(np.mean(list(rows.values()))),
        "seconds": round(time.perf_counter() - t0, 1),
        "protocol": asdict(proto),
    }
    path = cell_path(out, method, fold, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".tmp").write_text(json.dumps(cell, indent=1))
    path.with_suffix(".tmp").rename(path)  # a cell is there whole or not at all
    return cell


def reference_rows(d: Dataset, norm: Normalizer, test, method, rng, proto) -> dict:
    sd2 = norm.std["human"] ** 2
    if method == "noise_floor":
        floor = d.meta.get("noise_floor_mse")
        if floor is None:
            return {}
        return {int(u): float(np.mean(np.asarray(floor[int(u)]) / sd2)) for u in test}
    data = UserBatches(d.of_users(test), norm)
    out = {}
    for u in test:
        vals = []
        for _ in range(proto.repeats):
            _, q = data.episode_split(u, proto.n_support, proto.n_query, rng)
            vals.append(zero_velocity_mse(data.raw.human[q], data.raw.next_human[q], norm.std["human"]))
        out[int(u)] = float(np.mean(vals))
    return out


def evaluate(
    data_path: str,
    out: str,
    methods: list[str],
    proto: Protocol,
    log=print,
    executor: str = "local",
    address: str | None = None,
    retries: int = 2,
    progress: bool = True,
    reference: str = "ours",
) -> dict:
    """Every cell not yet written under `out`, on the executor (research/executors.py); the
    table of every cell written. A cell that fails after its retries is reported in the result's
    `failed` (name → error) while the others go on. Ratios are paired with `reference`."""
    load_npz(data_path)  # a missing or unreadable file: one line now, not a failure of every cell
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = [
        (m, f, s)
        for f in range(proto.folds)
        for s in range(proto.seeds)
        for m in methods
        if not cell_path(out_dir, m, f, s).exists()
    ]
    done = len(methods) * proto.folds * proto.seeds - len(todo)
    where = f"on Ray ({address or 'a local cluster'})" if executor == "ray" else f"with {proto.jobs} jobs"
    log(f"{done} cells done, {len(todo)} to run {where}")
    names = {(m, f, s): f"{m} fold {f} seed {s}" for m, f, s in todo}
    cells = [
        Cell(
            names[m, f, s],
            run_cell,
            {
                "data_path": data_path,
                "out": out,
                "method": m,
                "fold": f,
                "seed": s,
                "proto": proto,
                "data_name": data_path,
            },
            data=("data_path",),
            inputs=lambda o, m=m, f=f, s=s: _checkpoint_files(o, m, f, s),
            # Cells that share a training run come after the run they reuse.
            after=names.get((trained_as(m), f, s)) if m in SHARED_TRAINING else None,
            gpus=1.0 if proto.device.startswith("cuda") else 0.0,
        )
        for m, f, s in todo
    ]
    report = run(cells, out, executor, proto.jobs, address, retries, progress)
    for name, c in report.results.items():
        log(f"{name}: {c['mse']:.3e} ({c['seconds']} s)")
    for name, why in report.failed.items():
        log(f"{name}: FAILED after {retries + 1} tries: {why}")
    return {**summarize(out_dir, methods, proto, reference), "failed": report.failed}


def _checkpoint_files(out: Path, method: str, fold: int, seed: int) -> list[Path]:
    if method in REFERENCE_ROWS:  # computed without training
        return []
    stem = checkpoint_stem(out, method, fold, seed)
    return [stem.with_suffix(".json"), stem.with_suffix(".safetensors")]


def summarize(out_dir: Path, methods: list[str], proto: Protocol, reference: str = "ours") -> dict:
    cells = {}
    for m in methods:
        for f in range(proto.folds):
            for s in range(proto.seeds):
                if cell_path(out_dir, m, f, s).exists():
                    cells[m, f, s] = json.loads(cell_path(out_dir, m, f, s).read_text())
    rows = {}
    for m in methods:
        keys = [(f, s) for (mm, f, s) in cells if mm == m]
        if not keys:
            continue
        v = np.array([cells[m, f, s]["mse"] for f, s in keys])
        # Paired with the reference on the same fold and seed, so how hard a fold is cancels out.
        paired = np.array(
            [cells[m, f, s]["mse"] / cells[reference, f, s]["mse"] for f, s in keys if (reference, f, s) in cells]
        )
        gain = _gain_of_adapting([cells[m, f, s] for f, s in keys])
        rows[m] = {
            "mse": float(v.mean()),
            "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "cells": len(v),
            "ratio_to_ours": float(paired.mean()) if len(paired) else None,
            "ratio_to_ours_sd": float(paired.std(ddof=1)) if len(paired) > 1 else 0.0,
            "paper_mse": PAPER_MSE.get(m),
            "paper_ratio_to_ours": PAPER_MSE[m] / PAPER_MSE["ours"] if m in PAPER_MSE else None,
            **gain,
        }
    # "ratio_to_ours" keeps its name in the JSON; with another reference it is the ratio to that row.
    result = {"protocol": asdict(proto), "reference": reference, "rows": rows}
    (out_dir / "results.json").write_text(json.dumps(result, indent=2))
    (out_dir / "table.md").write_text(markdown(result))
    return result


def _gain_of_adapting(cells: list[dict]) -> dict:
    """Per test person, 1 − adapted ÷ unadapted MSE of the same model: mean and sd over people."""
    g = [
        1 - c["per_user"][u] / c["per_user_unadapted"][u]
        for c in cells
        if "per_user_unadapted" in c
        for u in c["per_user"]
    ]
    if len(g) < 2:
        return {}
    return {"gain_of_adapting": float(np.mean(g)), "gain_of_adapting_sd": float(np.std(g, ddof=1))}


def markdown(result: dict) -> str:
    p = result["protocol"]
    ref = result.get("reference", "ours")
    name = "ours" if ref == "ours" else LABELS.get(ref, ref)
    gains = any("gain_of_adapting" in r for r in result["rows"].values())
    full = p["folds"] * p["seeds"]  # a row with fewer cells (a run cut short) says so
    lines = [
        f"MSE of the next position (normalized units), mean ± sd over {p['folds']} folds × {p['seeds']} seed(s); "
        f"{p['steps']:,} meta-updates per model; support and query {p['n_support']}/{p['n_query']} samples from "
        f"different episodes, {p['repeats']} draws per test user.",
        "",
        f"Ratio to {name}: per fold and seed, then mean ± sd."
        + (
            " Gain of adapting: per test person, 1 − adapted ÷ unadapted MSE of the same model (φ = 0, the "
            "meta-learned or the fixed weights), mean ± sd over people."
            if gains
            else ""
        ),
        "",
        f"| method | MSE | ± sd | ratio to {'ours' if ref == 'ours' else ref} | paper MSE | paper ratio |"
        + (" gain of adapting |" if gains else ""),
        "|---|---:|---:|---:|---:|---:|" + ("---:|" if gains else ""),
    ]
    for m, r in result["rows"].items():
        ratio = f"{r['ratio_to_ours']:.3f} ± {r['ratio_to_ours_sd']:.3f}" if r["ratio_to_ours"] else "–"
        paper = f"{r['paper_mse']:.3e}" if r["paper_mse"] else "–"
        pratio = f"{r['paper_ratio_to_ours']:.3f}" if r["paper_ratio_to_ours"] else "–"
        label = LABELS.get(m, m) + (f" ({r['cells']} of {full} cells)" if r["cells"] < full else "")
        line = f"| {label} | {r['mse']:.3e} | {r['sd']:.1e} | {ratio} | {paper} | {pratio} |"
        if gains:
            g = r.get("gain_of_adapting")
            line += f" {g:.1%} ± {r['gain_of_adapting_sd']:.1%} |" if g is not None else " – |"
        lines.append(line)
    return "\n".join(lines) + "\n"
