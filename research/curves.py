"""Learning curves: MSE on unseen people against the number of meta-updates, per method.

One split: every method trains on the same users of one population, with a checkpoint at each
budget; each checkpoint is evaluated on the people of another population (support and query from
different trials, the same draws for every method and budget, so comparisons are paired).
Fine-tuning is evaluated from the fixed supervised model's checkpoints. Everything is a file: a
checkpoint's evaluation (`evals/METHOD_STEPS.json`) and the training state at the last budget
reached (`state/METHOD.pt`), so a run cut short resumes where it stopped.
"""

import json
import time
from pathlib import Path

import numpy as np
import torch

from models import checkpoint
from research.data import load_npz
from research.executors import Cell, run
from research.methods import CANDIDATES, WINDOW_ROWS, make, trained_as
from research.protocol import evaluate_users
from research.sampling import UserBatches
from research.training import train

METHODS = ("supervised_fixed", "supervised_finetuned", "reptile", "cavia", "maml", "ours_no_ue_init",
           "ours_no_bias_reduction", "ours")  # fmt: skip
# Not in 'all': ask for them with --methods. 'window' is the main rows with the window.
WINDOW = tuple(m.name for m in WINDOW_ROWS if m.name.removesuffix("_window") in METHODS)
EXTRA = ("ours_window", "maml_at_training_rate", *(m.name for m in WINDOW_ROWS if m.name != "ours_window"))
EXTRA += ("maml_at_training_rate_window", *(m.name for m in CANDIDATES))
RATIO_TOP = 1.6  # the ratio plot's upper limit
BUDGETS = (1000, 2000, 5000, 10000, 20000, 60000)
# Slowest first, so two workers finish together (measured meta-updates per second, one thread).
COST = {"maml": 4, "reptile": 2, "ours_no_bias_reduction": 1.5, "cavia": 1.5}
COST |= {f"{m}_window": 1.2 * c for m, c in (*COST.items(), ("ours", 1), ("supervised_fixed", 0.5))}
COST["ours_from_reptile_window"] = 1.8


def eval_path(out: Path, method: str, steps: int) -> Path:
    return out / "evals" / f"{method}_{steps}.json"


def run_method(
    train_path: str,
    eval_data: str,
    out: str,
    name: str,
    budgets: tuple[int, ...],
    train_users: list[int],
    evaluated_as: list[str],
    repeats: int,
    seed: int,
    data_name: str | None = None,
) -> str:
    """Train `name` up to the largest budget (resuming), evaluating every budget's checkpoint as
    each method of `evaluated_as` (those that reuse this training run)."""
    torch.set_num_threads(1)
    out = Path(out)
    unseen = load_npz(eval_data)
    for b in budgets:  # checkpoints already there (e.g. a method added that reuses them)
        stem = out / "checkpoints" / f"{name}_{b}"
        for m in evaluated_as:
            if stem.with_suffix(".json").exists() and not eval_path(out, m, b).exists():
                evaluate_checkpoint(stem, m, unseen, eval_path(out, m, b), checkpoint.describe(stem), repeats, seed)
    pending = [b for b in budgets if any(not eval_path(out, m, b).exists() for m in evaluated_as)]
    if not pending:
        return name
    d = load_npz(train_path)

    def on_milestone(step, net, norm, info):
        stem = out / "checkpoints" / f"{name}_{step}"
        if not stem.with_suffix(".json").exists():
            checkpoint.save(stem, net, norm, make(name).cfg.adapt, name, info)
        for m in evaluated_as:
            if not eval_path(out, m, step).exists():
                evaluate_checkpoint(stem, m, unseen, eval_path(out, m, step), info, repeats, seed)

    train(
        d.of_users(train_users),
        make(name),
        max(pending),
        seed=seed,
        progress=False,
        data_name=data_name or train_path,
        milestones=tuple(budgets),
        on_milestone=on_milestone,
        state_path=out / "state" / f"{name}.pt",
    )
    return name


def evaluate_checkpoint(stem: Path, method: str, unseen, path: Path, info: dict, repeats: int, seed: int) -> None:
    net, norm, _, _ = checkpoint.load(stem)
    m = make(method)
    data = UserBatches(unseen, norm, net.config.window)
    m.prepare(data)
    t0 = time.perf_counter()
    # The same generator seed for every method and budget: the same support and query rows.
    res = evaluate_users(m, net, norm, data, unseen.users, np.random.default_rng(seed), repeats=repeats)
    t = info["training"]
    row = {
        "method": method,
        "steps": t["steps"],
        "train_seconds": t["seconds"],
        "eval_seconds": round(time.perf_counter() - t0, 1),
        "repeats": repeats,
        "per_user": {str(r["user"]): r["adapted_mse"] for r in res["per_user"]},
        "population_per_user": {str(r["user"]): r["population_mse"] for r in res["per_user"]},
        "mse": res["adapted_mse"],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".tmp").write_text(json.dumps(row, indent=1))
    path.with_suffix(".tmp").replace(path)


def learning_curves(
    train_path: str,
    eval_data: str,
    out: str,
    methods=METHODS,
    budgets=BUDGETS,
    train_users: list[int] | None = None,
    repeats: int = 5,
    seed: int = 0,
    jobs: int = 2,
    log=print,
    executor: str = "local",
    address: str | None = None,
    retries: int = 2,
    progress: bool = True,
) -> dict:
    """One cell a training run, on the executor (research/executors.py); `failed` in the result
    names the runs that failed after their retries."""
    for path in (train_path, eval_data):
        load_npz(path)  # a missing or unreadable file: one line now, not a failure of every run
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if train_users is None:
        train_users = list(range(17))
    runs: dict[str, list[str]] = {}
    for m in methods:
        runs.setdefault(trained_as(m), []).append(m)
    order = sorted(runs, key=lambda r: -COST.get(r, 1))
    log(f"{len(order)} training runs to {max(budgets):,} updates: {', '.join(order)}")
    cells = [
        Cell(
            r,
            run_method,
            {
                "train_path": train_path,
                "eval_data": eval_data,
                "out": out,
                "name": r,
                "budgets": tuple(budgets),
                "train_users": train_users,
                "evaluated_as": runs[r],
                "repeats": repeats,
                "seed": seed,
                "data_name": train_path,
            },
            data=("train_path", "eval_data"),
            inputs=lambda o, r=r: _run_files(o, r, runs[r]),
        )
        for r in order
    ]
    report = run(cells, out, executor, jobs, address, retries, progress)
    for name in report.results:
        log(f"{name}: done")
    for name, why in report.failed.items():
        log(f"{name}: FAILED after {retries + 1} tries: {why}")
    return {**summarize(out_dir), "failed": report.failed}


def _run_files(out: Path, name: str, evaluated_as: list[str]) -> list[Path]:
    """What a training run reads back to resume: its checkpoints, their evaluations, its state."""
    files = [*(out / "checkpoints").glob(f"{name}_*"), out / "state" / f"{name}.pt"]
    return files + [p for m in evaluated_as for p in (out / "evals").glob(f"{m}_*.json")]


def load_evals(out_dir: Path) -> dict[str, dict[int, dict]]:
    evals: dict[str, dict[int, dict]] = {}
    for p in sorted((out_dir / "evals").glob("*.json")):
        row = json.loads(p.read_text())
        evals.setdefault(row["method"], {})[row["steps"]] = row
    return evals


def summarize(out_dir: Path, write: bool = True, methods=None, reference: str = "ours") -> dict:
    """Per method and budget (of `methods`, default all evaluated): mean and sd over people, and the
    per-person ratio to `reference` at the same budget (mean ± sd); the ranking at the largest
    budget every method reached."""
    found = load_evals(out_dir)
    order = [*METHODS, *EXTRA]
    kept = [m for m in found if methods is None or m in methods]
    evals = {m: found[m] for m in sorted(kept, key=lambda m: order.index(m) if m in order else len(order))}
    ours = evals.get(reference, {})
    table: dict[str, dict[str, dict]] = {}
    for m, by_steps in evals.items():
        for steps, row in sorted(by_steps.items()):
            v = np.array(list(row["per_user"].values()))
            cell = {"mse": float(v.mean()), "sd": float(v.std(ddof=1)), "people": len(v)}
            if steps in ours:
                r = np.array([row["per_user"][u] / ours[steps]["per_user"][u] for u in row["per_user"]])
                cell |= {"ratio_to_ours": float(r.mean()), "ratio_to_ours_sd": float(r.std(ddof=1))}
            table.setdefault(m, {})[str(steps)] = cell
    common = set.intersection(*(set(int(s) for s in t) for t in table.values())) if table else set()
    top = max(common) if common else None
    ranking = sorted(table, key=lambda m: table[m][str(top)]["mse"]) if top else []
    result = {"table": table, "largest_common_budget": top, "ranking": ranking, "reference": reference}
    if write:
        (out_dir / "curves.json").write_text(json.dumps(result, indent=2))
    return result


def markdown(result: dict) -> str:
    from research.evaluation import LABELS

    table = result["table"]
    budgets = sorted({int(s) for t in table.values() for s in t})
    head = "| method | " + " | ".join(f"{b:,}" for b in budgets) + " |"
    lines = [
        "MSE on the unseen people (mean over people; ± sd over people), by meta-updates:",
        "",
        head,
        "|---|" + "---:|" * len(budgets),
    ]
    for m, t in table.items():
        cells = [f"{t[str(b)]['mse']:.3e} ± {t[str(b)]['sd']:.1e}" if str(b) in t else "–" for b in budgets]
        lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    ref = result.get("reference", "ours")
    name = "ours" if ref == "ours" else LABELS.get(ref, ref)
    lines += ["", f"Ratio to {name} at the same budget (per person, then mean ± sd over people):", "", head]
    lines.append("|---|" + "---:|" * len(budgets))
    for m, t in table.items():
        if m == ref:
            continue
        cells = [
            f"{t[str(b)]['ratio_to_ours']:.3f} ± {t[str(b)]['ratio_to_ours_sd']:.3f}"
            if "ratio_to_ours" in t.get(str(b), {})
            else "–"
            for b in budgets
        ]
        lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    if result["ranking"]:
        names = ", ".join(LABELS.get(m, m).strip("*") for m in result["ranking"])
        lines += ["", f"Ranking at {result['largest_common_budget']:,} updates (best first): {names}."]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    """MSE against meta-updates (log axes) with the standard error over people, and the per-person
    ratio to ours with its sd; a ratio off the scale (a diverged model) is named, not drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from research.evaluation import LABELS

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    offscale = []
    for m, t in result["table"].items():
        steps = sorted(int(s) for s in t)
        mse = np.array([t[str(s)]["mse"] for s in steps])
        se = np.array([t[str(s)]["sd"] / np.sqrt(t[str(s)]["people"]) for s in steps])
        label = LABELS.get(m, m).strip("*")
        (line,) = axes[0].plot(steps, mse, marker="o", label=label, lw=2.5 if m == "ours" else 1.5)
        axes[0].fill_between(steps, mse - se, mse + se, color=line.get_color(), alpha=0.15)
        rs = [s for s in steps if "ratio_to_ours" in t[str(s)] and t[str(s)]["ratio_to_ours"] <= RATIO_TOP]
        off = [s for s in steps if t[str(s)].get("ratio_to_ours", 0) > RATIO_TOP]
        if off:
            offscale.append(f"{label} at {', '.join(f'{s:,}' for s in off)}")
        if m != "ours" and rs:
            r = np.array([t[str(s)]["ratio_to_ours"] for s in rs])
            sd = np.array([t[str(s)]["ratio_to_ours_sd"] for s in rs])
            axes[1].errorbar(rs, r, yerr=sd, marker="o", capsize=3, label=label, color=line.get_color())
    axes[0].set(xscale="log", yscale="log", xlabel="meta-updates", ylabel="MSE on unseen people (normalized)")
    axes[0].set_title("MSE (band: ± standard error over people)")
    axes[1].axhline(1.0, color="k", lw=1)
    axes[1].set(xscale="log", xlabel="meta-updates", ylabel="MSE / ours, per person", ylim=(0, RATIO_TOP))
    if offscale:
        note = "off the scale: " + "; ".join(offscale)
        axes[1].text(0.02, 0.98, note, transform=axes[1].transAxes, va="top", fontsize=7)
    axes[1].set_title("ratio to ours (bars: ± sd over people)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
