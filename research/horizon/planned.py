"""Training the plan forecaster (models/planned.py) on what a planner asks: planned segments and
counterfactual pairs of the training people.

Two losses, in the network's normalized units (each step's error over that step's spread):
- the forecast: every step of a segment, from any row of it (the plan then covers fewer steps; the
  reference is held after its end and those steps carry no loss);
- the contrast: for each pair, two plans from one state, the difference of the two forecasts against
  the difference of the two outcomes, each step over the spread of that difference.

Each person's vector is the served window model's, adapted from random supports of two episodes
as `POST /adapt` adapts it (`person_vectors`), so the forecaster reads the vectors people have.
"""

import json
import time

import numpy as np
import torch

from models.api import Model
from models.files import paths
from models.horizon import Kinematics
from models.planned import PlanConfig, PlanForecaster, PlanNet, PlanStats, plan_features, save
from models.window import segment_starts
from research.data import Dataset
from research.horizon.evaluation import Planned, pair_starts
from research.horizon.problems import ProblemSource, joined, segment_length, start_rows, support_split
from research.horizon.training import person_vectors
from research.training import code_revision

LATEST_START = 25  # a training problem starts at most this many steps into its segment


class Rows:
    """Forecast problems from any row of a planned segment: the window up to it, the plan from it
    held past the segment's end, the outcome and the mask of the steps the plan covers."""

    def __init__(self, d: Dataset, window: int, horizon: int):
        self.d, self.window, self.horizon = d, window, horizon
        self.rows = joined(d)
        self.episode_start = segment_starts(d.user, d.episode)

    def at(self, t: np.ndarray):
        d, t = self.d, np.asarray(t)
        lags = np.arange(-(self.window - 1), 1)[None]
        window = self.rows[np.maximum(t[:, None] + lags, self.episode_start[t][:, None])]
        k = np.arange(self.horizon)[None]
        left = segment_length(d) - d.plan_step[t]  # steps the plan still covers
        ahead = t[:, None] + np.minimum(k, left[:, None] - 1)
        mask = k < left[:, None]
        return (
            window,
            d.reference[ahead].astype(np.float32),
            d.guide_gains[t].astype(np.float32),
            d.next_human[ahead].astype(np.float32),
            mask,
        )


def fit_stats(d: Dataset, kin: Kinematics, c: PlanConfig, source: Rows, deltas: np.ndarray, rng) -> PlanStats:
    rows = source.rows
    first = np.flatnonzero(d.plan_step == 0)
    window, ref, gains, truth, _ = source.at(rng.choice(first, min(len(first), 4000), replace=False))
    scratch = PlanStats(
        rows.mean(0),
        rows.std(0) + 1e-9,
        d.human.std(0),
        d.robot.std(0) + 1e-9,
        np.abs(d.guide_gains).mean(0) + 1e-9,
        1.0,
        np.ones((c.horizon, c.human_dim), np.float32),
        np.stack([d.human.min(0), d.human.max(0)]),
    )
    _, _, _, cv = plan_features(scratch, kin, window, ref, gains)
    step_std = np.sqrt(((truth - cv) ** 2).mean(0)) + 1e-6
    walls = np.stack([np.minimum(d.human.min(0), d.next_human.min(0)), np.maximum(d.human.max(0), d.next_human.max(0))])
    return PlanStats(
        scratch.row_mean,
        scratch.row_std,
        scratch.human_std,
        scratch.force_std,
        scratch.gains_scale,
        float(deltas.std()) + 1e-9,
        step_std.astype(np.float32),
        walls.astype(np.float32),
        d.guide_gains.max(0).astype(np.float32),
    )


def torch_stats(s: PlanStats) -> PlanStats:
    return PlanStats(
        **{k: (v if k == "person_std" or v is None else torch.as_tensor(v)) for k, v in s.__dict__.items()}
    )


def train_planned(
    base_stem,
    plans: Dataset,
    pairs: Dataset,
    steps: int,
    seed: int,
    out,
    contrast_weight: float = 1.0,
    batch: int = 256,
    pair_batch: int = 128,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    width: int = 512,
    log=print,
) -> PlanForecaster:
    """Train a PlanNet on `plans` (segments) and `pairs` (counterfactual pairs) of the same people;
    write `out` (.safetensors + .json)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    base = Model(base_stem)
    kin = Kinematics.from_dict(plans.meta["kinematics"])
    horizon = segment_length(plans)
    vectors = person_vectors(base, plans, plans.users, rng)
    deltas = np.stack([v for vs in vectors.values() for v in vs])
    c = PlanConfig(
        plans.state.shape[1] + plans.robot.shape[1] + plans.human.shape[1],
        plans.human.shape[1],
        base.window,
        horizon,
        deltas.shape[1],
        width=width,
    )
    source, pair_source = Rows(plans, c.window, horizon), Rows(pairs, c.window, horizon)
    stats = fit_stats(plans, kin, c, source, deltas, rng)
    ts = torch_stats(stats)
    starts = np.flatnonzero((plans.plan_step >= 0) & (plans.plan_step <= LATEST_START))
    twins = {int(u): pair_starts(pairs, u) for u in pairs.users}
    a_all = np.concatenate([twins[u][0] for u in twins])
    b_all = np.concatenate([twins[u][1] for u in twins])
    gap_std = torch.as_tensor(
        np.sqrt(
            ((pairs.next_human[pair_ahead(a_all, horizon)] - pairs.next_human[pair_ahead(b_all, horizon)]) ** 2).mean(0)
        )
        + 1e-6
    )
    net = PlanNet(c)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def delta_of(users):
        return torch.as_tensor(np.stack([vectors[int(u)][rng.integers(len(vectors[int(u)]))] for u in users]))

    def run(src, t, delta):
        window, ref, gains, truth, mask = src.at(t)
        x, _, _, cv = plan_features(ts, kin, *map(torch.as_tensor, (window, ref, gains)), xp=torch)
        return net(x, delta / stats.person_std), torch.as_tensor(truth), cv, torch.as_tensor(mask)

    t0, record = time.perf_counter(), []
    for step in range(1, steps + 1):
        t = rng.choice(starts, batch)
        out_n, truth, cv, mask = run(source, t, delta_of(plans.user[t]))
        err = (out_n - (truth - cv) / ts.step_std) ** 2
        forecast_loss = (err * mask[..., None]).sum() / (mask.sum() * c.human_dim)
        i = rng.integers(len(a_all), size=pair_batch)
        delta = delta_of(pairs.user[a_all[i]])
        out_a, truth_a, cv_a, _ = run(pair_source, a_all[i], delta)
        out_b, truth_b, cv_b, _ = run(pair_source, b_all[i], delta)
        moved = (out_a - out_b) * ts.step_std + (cv_a - cv_b)
        contrast_loss = (((moved - (truth_a - truth_b)) / gap_std) ** 2).mean()
        loss = forecast_loss + contrast_weight * contrast_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0 or step == steps:
            row = {
                "step": step,
                "forecast": round(forecast_loss.item(), 4),
                "contrast": round(contrast_loss.item(), 4),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            record.append(row)
            log(json.dumps(row))
    net.eval()
    info = {
        "base_model_version": base.version,
        "steps": steps,
        "seed": seed,
        "batch": batch,
        "pair_batch": pair_batch,
        "lr": lr,
        "weight_decay": weight_decay,
        "contrast_weight": contrast_weight,
        "latest_start": LATEST_START,
        "data": plans.meta.get("path", ""),
        "pairs": pairs.meta.get("path", ""),
        "train_users": [int(u) for u in plans.users],
        "seconds": round(time.perf_counter() - t0, 1),
        "code_revision": code_revision(),
        "log": record,
    }
    save(out, net, stats, kin, info)
    return PlanForecaster(net, stats, kin)


def pair_ahead(first: np.ndarray, horizon: int) -> np.ndarray:
    return first[:, None] + np.arange(horizon)[None]


LEVELS = (0.5, 0.8, 0.9, 0.95, 0.99)


def calibrate(stem, base_stem, d: Dataset, seed: int, level: float = 0.9) -> dict:
    """The region of every step, split conformal on people the forecaster was not trained on:
    per person a support of two episodes (the registration) gives δ and the scale, the RMS of the
    served model's error on it; every planned segment of their other episodes is forecast from
    its first row; per step, the quantiles of the distance to the outcome over the scale. Written
    into the checkpoint's JSON (`regions`; the weights and so the version are unchanged)."""
    f = Planned(stem, base_stem)
    horizon = segment_length(d)
    src = ProblemSource(d, f.model.config.window)
    ratios, people = [], []
    for u in d.users:
        rng = np.random.default_rng([seed, int(u)])
        support, rest = support_split(d, u, rng)
        delta, scale = f.person_and_scale(d, support)
        pr = src.at(start_rows(d, horizon, rest, first_only=True), horizon)
        ratios.append(np.linalg.norm(f.forecast(pr, delta) - pr.truth, axis=-1) / scale)
        people.append(scale)
    r = np.concatenate(ratios)
    n = len(r)
    # The conformal quantile: the ⌈(n + 1) p⌉-th smallest of n.
    quantiles = {f"{p:g}": np.sort(r, 0)[min(n - 1, int(np.ceil((n + 1) * p)) - 1)].tolist() for p in LEVELS}
    regions = {
        "default_level": level,
        "quantiles": quantiles,
        "population_scale": float(np.median(people)),
        "scale": "sqrt of the served model's support MSE after adaptation (normalized units)",
        "data": d.meta.get("path", ""),
        "people": len(people),
        "problems": n,
        "seed": seed,
    }
    _, meta = paths(stem)
    doc = json.loads(meta.read_text())
    doc["regions"] = regions
    meta.write_text(json.dumps(doc, indent=1))
    return regions
