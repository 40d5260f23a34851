"""Meta-training loop shared by every method: sample users, meta-loss, Adam, periodic validation."""

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models import checkpoint
from models.normalization import Batch, Normalizer
from models.window import alone
from research.data import Dataset
from research.methods.base import Method
from research.protocol import evaluate_users
from research.sampling import UserBatches


def code_revision() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def train(
    d: Dataset,
    method: Method,
    steps: int,
    seed: int = 0,
    val_users: list[int] | None = None,
    val_every: int = 1000,
    out: str | Path | None = None,
    log_path: str | Path | None = None,
    progress: bool = True,
    data_name: str = "",
    milestones: tuple[int, ...] = (),
    on_milestone=None,
    state_path: str | Path | None = None,
    device: str = "cpu",
):
    """Meta-train `method` with its settings (`method.cfg`) on the users of `d` (minus `val_users`,
    kept for validation). The checkpoint records those settings whole.

    At each step in `milestones`, `on_milestone(step, net, norm, info)` is called and, with
    `state_path`, the whole training state (weights, Adam, both random generators) is saved there,
    so that a later call with the same arguments resumes after the last milestone reached and
    follows the same path as an uninterrupted run. `device` ("cuda" where a GPU is lent) holds
    the network and the data; the checkpoint is written from CPU copies."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    val_users = list(val_users or [])
    train_users = np.array([u for u in d.users if u not in val_users])
    norm = Normalizer.fit(d.of_users(train_users), method.cfg.target)
    data = UserBatches(d, norm, method.cfg.widths.window, device)
    method.prepare(data)
    net = method.build(method.cfg.widths.net_config(d.dims)).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=method.cfg.outer_lr)
    start, validation_log, spent = 0, [], 0.0
    if state_path and Path(state_path).exists():
        saved = torch.load(state_path, weights_only=False, map_location=device)
        net.load_state_dict(saved["net"])
        opt.load_state_dict(saved["opt"])
        rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"].cpu())
        start, validation_log, spent = saved["step"], saved["validation_log"], saved["seconds"]
    log = open(log_path, "a") if log_path else None  # noqa: SIM115
    t0 = time.perf_counter() - spent
    bar = tqdm(range(start + 1, steps + 1), desc=f"train {method.name}", disable=not progress, mininterval=2)
    for step in bar:
        method.begin_step(step, steps)
        support, query = method.sample(data, train_users, rng)
        if method.cfg.window_dropout:
            query = without_windows(query, method.cfg.widths.window, method.cfg.window_dropout, rng)
        loss, stats = method.meta_loss(net, support, query)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if val_users and (step % val_every == 0 or step == steps):
            net.eval()
            v = evaluate_users(method, net, norm, data, val_users, np.random.default_rng(seed + 1), repeats=3)
            net.train()
            row = {
                "step": step,
                "seconds": round(time.perf_counter() - t0, 1),
                "loss": loss.item(),
                **stats,
                "val_adapted_mse": v["adapted_mse"],
                "val_population_mse": v["population_mse"],
                "val_zero_velocity_mse": v["zero_velocity_mse"],
            }
            validation_log.append(row)
            msg = json.dumps(row)
            if progress:
                tqdm.write(msg)
            if log:
                log.write(msg + "\n")
                log.flush()
        if step in milestones:
            seconds = time.perf_counter() - t0
            if on_milestone:
                net.eval()
                on_milestone(
                    step,
                    net,
                    norm,
                    describe(d, method, train_users, val_users, step, seed, seconds, validation_log, data_name),
                )
                net.train()
            if state_path:
                save_state(state_path, net, opt, rng, step, validation_log, seconds)
    elapsed = time.perf_counter() - t0
    if log:
        log.close()
    net.eval()
    info = describe(d, method, train_users, val_users, steps, seed, elapsed, validation_log, data_name)
    version = checkpoint.save(out, net, norm, method.cfg.adapt, method.name, info) if out else None
    return net, norm, info, version


def without_windows(b: Batch, window: int, p: float, rng: np.random.Generator) -> Batch:
    """`b` with a random fraction `p` of its rows reading their row alone (models/window.alone)."""
    rows = torch.as_tensor(rng.random(b.xs.shape[:-1]) < p, device=b.xs.device)
    return Batch(*(alone(x, window, rows) for x in (b.xs, b.xr, b.xh)), b.y, b.target)


def describe(d, method, train_users, val_users, steps, seed, seconds, validation_log, data_name) -> dict:
    """The checkpoint's `training` record (and the data's kinematics, which forecasts read)."""
    return {
        **({"kinematics": d.meta["kinematics"]} if "kinematics" in d.meta else {}),
        "training": {
            "data": data_name,
            "train_users": [int(u) for u in train_users],
            "val_users": [int(u) for u in val_users],
            "steps": steps,
            "seed": seed,
            "seconds": round(seconds, 1),
            "meta_updates_per_second": round(steps / seconds, 2) if seconds else None,
            "method_config": method.cfg.to_dict(),
            "code_revision": code_revision(),
            "torch": torch.__version__,
            "validation_log": list(validation_log),
        },
    }


def save_state(path, net, opt, rng, step, validation_log, seconds) -> None:
    """Written whole or not at all: a run killed mid-write resumes from the previous milestone."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "net": net.state_dict(),
        "opt": opt.state_dict(),
        "rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "step": step,
        "validation_log": validation_log,
        "seconds": seconds,
    }
    torch.save(state, path.with_suffix(".tmp"))
    path.with_suffix(".tmp").replace(path)
