"""Models that forecast, trained on a rollout loss (models/horizon.py rolls them out).

`rollout_tune`: a one-step model fine-tuned on the error of its own rollouts, the guidance force
recomputed from the plan at every step, over a curriculum of horizons up to the segments' length.
The per-person part stays the base model's: each person's vector is adapted by the base model on
the one-step support loss (as the service adapts it at `POST /adapt`) and conditions every step
of the rollout, so the tuned model serves the vectors people already have. Backpropagating
through the whole rollout trains on the model's own predictions, which DaD's corrections
approximate for models that cannot be differentiated through; none are added.

`DirectForecaster`: one network that reads the row at t and the whole plan and outputs every step
at once (population only: it has no per-person part).
"""

import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from models import checkpoint
from models.api import Model
from models.contract import INPUTS
from models.horizon import Kinematics, rollout
from research.data import Dataset
from research.horizon.problems import ProblemSource, segment_length, start_rows, support_split
from research.training import code_revision

CURRICULUM = (5, 10, 20, 50)  # horizons (at most the segments' length), each for an equal share of the updates


def torch_step(p, norm, vector: torch.Tensor, personal: str, past: torch.Tensor):
    """The rollout's step for a prediction network `p` in training: the next raw row (B, Σd) →
    the next hand (B, dh), its window the rows before (from `past`, (B, H−1, Σd)), concatenated
    rather than written in place so that autograd can see through it. `vector` (B, E) is each
    problem's person (φ, or the bias offset δ)."""
    mean = torch.as_tensor(np.concatenate([norm.mean[k] for k in INPUTS]), dtype=torch.float32)
    std = torch.as_tensor(np.concatenate([norm.std[k] for k in INPUTS]), dtype=torch.float32)
    key = "step" if norm.target == "residual" else "human"
    out_mean = torch.as_tensor(norm.mean[key], dtype=torch.float32)
    out_std = torch.as_tensor(norm.std[key], dtype=torch.float32)
    c = p.config
    cuts = (c.state_dim, c.state_dim + c.robot_dim)
    window = past[:, -(c.window - 1) :] if c.window > 1 else past[:, :0]

    def step(row: torch.Tensor) -> torch.Tensor:
        nonlocal window
        w = torch.cat([window, row[:, None]], 1)
        window = w[:, 1:]
        x = (w - mean) / std
        b = len(x)
        xs, xr, xh = x[..., : cuts[0]], x[..., cuts[0] : cuts[1]], x[..., cuts[1] :]
        a = p.head_input(p.trunk(xs.reshape(b, -1), xr.reshape(b, -1), xh.reshape(b, -1)))
        out = p.out(torch.relu(a + vector)) if personal == "bias" else p.head_from_input(a, vector[:, None])[:, 0]
        y = out * out_std + out_mean
        return row[:, cuts[1] :] + y if norm.target == "residual" else y

    return step


def person_vectors(base: Model, d: Dataset, users, rng: np.random.Generator, per_user: int = 6) -> dict[int, list]:
    """Per user, `per_user` vectors the base model adapts from random supports of two episodes."""
    out = {}
    for u in users:
        out[int(u)] = []
        for _ in range(per_user):
            s, _ = support_split(d, u, rng)
            phi, _ = base.adapt(d.state[s], d.robot[s], d.human[s], d.next_human[s], episode=d.episode[s])
            out[int(u)].append(phi)
    return out


def rollout_tune(
    base_stem,
    d: Dataset,
    steps: int,
    seed: int,
    out,
    hold_force: bool = False,
    k_users: int = 5,
    per_user: int = 32,
    lr: float = 2e-4,
    log=print,
) -> str:
    """Fine-tune `base_stem` on rollouts over `d`'s planned segments; write checkpoint `out`.
    `hold_force`: the plan-blind model, whose rollouts hold the force measured at t."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    base = Model(base_stem)
    net, norm, adapt_cfg, doc = checkpoint.load(base_stem)
    p = net.predictor
    for prm in p.parameters():
        prm.requires_grad_(True)
    net.train()
    kin = Kinematics.from_dict(d.meta["kinematics"])
    mats = tuple(torch.as_tensor(a) for a in kin.matrices(p.config.state_dim, p.config.human_dim))
    human_std = torch.as_tensor(norm.std["human"], dtype=torch.float32)
    users = d.users
    vectors = person_vectors(base, d, users, rng)
    source = ProblemSource(d, p.config.window)
    curriculum = tuple(sorted({min(h, segment_length(d)) for h in CURRICULUM}))
    starts = {h: {int(u): start_rows(d, h, np.flatnonzero(d.user == u)) for u in users} for h in curriculum}
    opt = torch.optim.Adam(p.parameters(), lr=lr)
    t0, record = time.perf_counter(), []
    for step in range(1, steps + 1):
        horizon = curriculum[(step - 1) * len(curriculum) // steps]
        chosen = rng.choice(users, min(k_users, len(users)), replace=False)
        rows = np.concatenate([rng.choice(starts[horizon][int(u)], per_user) for u in chosen])
        picked = [vectors[int(u)][rng.integers(len(vectors[int(u)]))] for u in chosen]
        vec = torch.as_tensor(np.repeat(np.stack(picked), per_user, 0))
        pr = source.at(rows, horizon)
        t = {
            k: torch.as_tensor(getattr(pr, k))
            for k in ("state", "robot", "human", "past", "reference", "gains", "truth")
        }
        pos, _ = rollout(
            torch_step(p, norm, vec, base.personal, t["past"]),
            kin,
            mats,
            t["state"],
            t["robot"],
            t["human"],
            t["reference"],
            t["gains"],
            hold_force=hold_force,
            xp=torch,
        )
        loss = (((pos - t["truth"]) / human_std) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(p.parameters(), 1.0)
        opt.step()
        if step % 100 == 0 or step == steps:
            row = {"step": step, "horizon": horizon, "loss": loss.item(), "seconds": round(time.perf_counter() - t0, 1)}
            record.append(row)
            log(json.dumps(row))
    net.eval()
    method = doc["method"] + ("_plan_blind" if hold_force else "_horizon")
    info = {
        "kinematics": kin.to_dict(),
        "horizon": {
            "base_model_version": doc["model_version"],
            "hold_force": hold_force,
            "curriculum": list(curriculum),
            "steps": steps,
            "seed": seed,
            "k_users": k_users,
            "problems_per_user": per_user,
            "lr": lr,
            "data": d.meta.get("path", ""),
            "train_users": [int(u) for u in users],
            "seconds": round(time.perf_counter() - t0, 1),
            "code_revision": code_revision(),
            "log": record,
        },
    }
    return checkpoint.save(out, net, norm, adapt_cfg, method, info)


class DirectForecaster(nn.Module):
    """[row at t, plan reference − hand, gains] (normalized) → the hand at t+1 … t+T at once."""

    def __init__(self, row_dim: int, human_dim: int, horizon: int, width: int = 256):
        super().__init__()
        self.horizon, self.human_dim = horizon, human_dim
        n_in = row_dim + horizon * human_dim + 3
        self.net = nn.Sequential(
            nn.Linear(n_in, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, horizon * human_dim)
        )

    def forward(self, x):
        return self.net(x).unflatten(-1, (self.horizon, self.human_dim))


class Direct:
    """A trained DirectForecaster with the normalization it reads (statistics of its training rows)."""

    def __init__(self, model: DirectForecaster, stats: dict):
        self.model, self.stats = model, {k: torch.as_tensor(v, dtype=torch.float32) for k, v in stats.items()}

    def inputs(self, pr) -> torch.Tensor:
        s = self.stats
        row = torch.as_tensor(np.concatenate([pr.state, pr.robot, pr.human], 1))
        rel = torch.as_tensor(pr.reference - pr.human[:, None]) / s["human_std"]
        gains = torch.as_tensor(pr.gains) / s["gains_scale"]
        return torch.cat([(row - s["row_mean"]) / s["row_std"], rel.flatten(1), gains], 1)

    def forecast(self, pr) -> np.ndarray:
        with torch.no_grad():
            out = self.model(self.inputs(pr)) * self.stats["human_std"]
        return (torch.as_tensor(pr.human)[:, None] + out).numpy()

    def save(self, stem):
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        save_file(
            {k: v.contiguous() for k, v in self.model.state_dict().items()}, str(stem.with_suffix(".safetensors"))
        )
        m = self.model
        doc = {
            "row_dim": m.net[0].in_features - m.horizon * m.human_dim - 3,
            "human_dim": m.human_dim,
            "horizon": m.horizon,
        }
        doc["width"] = m.net[0].out_features
        doc["stats"] = {k: v.tolist() for k, v in self.stats.items()}
        stem.with_suffix(".json").write_text(json.dumps(doc, indent=2))

    @classmethod
    def load(cls, stem) -> "Direct":
        stem = Path(stem)
        doc = json.loads(stem.with_suffix(".json").read_text())
        m = DirectForecaster(doc["row_dim"], doc["human_dim"], doc["horizon"], doc["width"])
        m.load_state_dict(load_file(str(stem.with_suffix(".safetensors"))))
        m.eval()
        return cls(m, doc["stats"])


def train_direct(d: Dataset, steps: int, seed: int, out, batch: int = 256, lr: float = 1e-3, log=print) -> Direct:
    """A DirectForecaster over every planned segment of `d`, from its first row."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    horizon = int(d.meta["plans"]["horizon"])
    source = ProblemSource(d, 1)
    starts = start_rows(d, horizon, first_only=True)
    rows = source.rows
    stats = {
        "row_mean": rows.mean(0),
        "row_std": rows.std(0) + 1e-9,
        "human_std": d.human.std(0),
        "gains_scale": np.abs(d.guide_gains).mean(0),
    }
    model = DirectForecaster(rows.shape[1], d.human.shape[1], horizon)
    direct = Direct(model, stats)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        pr = source.at(rng.choice(starts, batch), horizon)
        target = (torch.as_tensor(pr.truth - pr.human[:, None])) / direct.stats["human_std"]
        loss = ((model(direct.inputs(pr)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 500 == 0 or step == steps:
            log(json.dumps({"step": step, "loss": loss.item(), "seconds": round(time.perf_counter() - t0, 1)}))
    model.eval()
    direct.save(out)
    return direct
