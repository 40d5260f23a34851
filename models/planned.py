"""A forecaster trained on what a planner asks (docs/RESULTS.md §13): one network reads the present
(the last H rows), the whole plan and the person, and answers every step of the horizon at once.

A planner compares the forecasts of its candidate plans, so what it needs right is the difference a
plan makes. The network sees the plan twice: its reference relative to the hand, and the force
that reference would exert on a hand that kept its velocity (the spring-damper of
`models/horizon.guidance_force`), so that what the plan does to the force is an input rather than
something to infer. It answers, per step, the hand's deviation from constant velocity in units of
that step's spread in training, so the first steps weigh as much in its loss as the last.

The person is the vector the served window model adapts at registration (its bias offset δ): a
learned projection to a few numbers conditions how the hand answers guidance. δ = 0 is the
population.

The hand is bounded by the table's walls: positions are held inside the box the training hands
spanned (the simulator stops the hand at the walls, airhockey/simulate.py), and a forecast's
velocity there is the clipped path's.

One `PlanNet` is trained (torch) and served as numpy arrays (`PlanForecaster`): three matrix
products for K plans, with no loop over the steps.
"""

from dataclasses import asdict, dataclass

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from models.checkpoint import CheckpointError, describe, digest, write
from models.files import paths
from models.horizon import Kinematics, guidance_force


@dataclass(frozen=True)
class PlanConfig:
    row_dim: int  # Σd of a joined row [state, robot, human]
    human_dim: int
    window: int  # H rows ending at t
    horizon: int  # T steps answered at once
    person_dim: int  # the served model's bias
    person_rank: int = 8
    width: int = 512


@dataclass(frozen=True)
class PlanStats:
    """Normalization, from the training rows and problems only."""

    row_mean: np.ndarray  # (Σd,)
    row_std: np.ndarray
    human_std: np.ndarray  # (dh,)
    force_std: np.ndarray  # (dr,)
    gains_scale: np.ndarray  # (3,)
    person_std: float  # δ's spread over the training people
    step_std: np.ndarray  # (T, dh) the deviation from constant velocity at each step
    walls: np.ndarray  # (2, dh) the lowest and highest hand of training
    gains_max: np.ndarray | None = None  # (3,) the highest gains of training: a plan past them is refused

    def to_dict(self) -> dict:
        return {k: None if v is None else np.asarray(v).tolist() for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "PlanStats":
        given = {k: v for k, v in d.items() if v is not None}
        fields: dict = {k: (float(v) if k == "person_std" else np.asarray(v, np.float32)) for k, v in given.items()}
        return cls(**fields)


class PlanNet(nn.Module):
    def __init__(self, c: PlanConfig):
        super().__init__()
        self.config = c
        n_in = c.window * c.row_dim + 2 * c.horizon * c.human_dim + 3 + c.person_rank
        self.person = nn.Linear(c.person_dim, c.person_rank, bias=False)
        self.body = nn.Sequential(
            nn.Linear(n_in, c.width),
            nn.ReLU(),
            nn.Linear(c.width, c.width),
            nn.ReLU(),
            nn.Linear(c.width, c.horizon * c.human_dim),
        )

    def forward(self, plan_features: torch.Tensor, person: torch.Tensor) -> torch.Tensor:
        x = torch.cat([plan_features, self.person(person)], -1)
        return self.body(x).unflatten(-1, (self.config.horizon, self.config.human_dim))


def plan_features(s: PlanStats, kin: Kinematics, window, reference, gains, xp=np):
    """The inputs but the person's: window (B, H, Σd) the rows up to t, oldest first; reference
    (B, T, dh) the plan at t … t+T−1; gains (B, 3). Returns (features, hand, velocity, cv) with cv
    (B, T, dh) the constant-velocity path at t+1 … t+T."""
    b, t, dh = reference.shape
    hand = window[:, -1, -dh:]
    velocity = window[:, -1, list(kin.hand_velocity)] / kin.scale
    k = xp.arange(t + 1, dtype=reference.dtype)[None, :, None] * kin.dt
    path = hand[:, None] + velocity[:, None] * k  # the hand at t … t+T
    force = guidance_force(
        reference.reshape(b * t, dh),
        path[:, :t].reshape(b * t, dh),
        (velocity[:, None] + 0 * reference).reshape(b * t, dh),
        (gains[:, None] + 0 * reference[..., :1]).reshape(b * t, -1),
        xp,
    ).reshape(b, t, -1)
    parts = [
        ((window - s.row_mean) / s.row_std).reshape(b, -1),
        ((reference - hand[:, None]) / s.human_std).reshape(b, -1),
        (force / s.force_std).reshape(b, -1),
        gains / s.gains_scale,
    ]
    return xp.concatenate(parts, -1), hand, velocity, path[:, 1:]


def positions_from(s: PlanStats, out, hand, cv, xp=np):
    """Positions (B, T, dh) from the network's normalized deviations, inside the walls, and the
    position before each (the hand now before the first), from which a step's velocity follows."""
    pos = cv + out * s.step_std
    pos = xp.minimum(xp.maximum(pos, s.walls[0]), s.walls[1])
    prev = xp.concatenate([hand[:, None], pos[:, :-1]], 1)
    return pos, prev


class PlanForecaster:
    """A trained PlanNet as numpy arrays (the serving path)."""

    def __init__(self, net: PlanNet, stats: PlanStats, kin: Kinematics, info: dict | None = None):
        sd = {k: v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()}
        self.config, self.stats, self.kinematics = net.config, stats, kin
        self._person = sd["person.weight"].T / np.float32(stats.person_std)
        self._layers = [(sd[f"body.{i}.weight"].T.copy(), sd[f"body.{i}.bias"]) for i in (0, 2, 4)]
        self.info = info or {}  # the checkpoint's JSON
        # The region of every step (docs/RESULTS.md §13): a radius `quantile[k] · scale`, scale the
        # person's RMS one-step support error, calibrated on people the model was not trained on.
        self.regions = self.info.get("regions")
        # How the state moves while a plan longer than the horizon goes on from its own rows:
        # M^j, the state's columns away from the hand after j steps, and the hand's columns.
        m, self._hand, self._origin = kin.matrices(net.config.row_dim - 2 * net.config.human_dim, net.config.human_dim)
        self._powers = np.stack(
            [np.linalg.matrix_power(m.astype(np.float64), j) for j in range(net.config.horizon + 1)]
        )

    def forecast(self, window: np.ndarray, reference: np.ndarray, gains: np.ndarray, delta: np.ndarray):
        """One present, K plans: window (H, Σd), reference (K, T, dh), gains (K, 3), delta (P,) →
        positions and velocities (K, T, dh)."""
        return self.forecast_each(np.broadcast_to(window, (len(reference), *window.shape)), reference, gains, delta)

    def forecast_each(self, windows: np.ndarray, reference: np.ndarray, gains: np.ndarray, delta: np.ndarray):
        """B presents, a plan each: windows (B, H, Σd); delta (P,) or (B, P). A plan longer than the
        trained horizon is forecast a horizon at a time, each from the last H rows of the one before
        (the state moved by the kinematics, the force recomputed from the plan)."""
        n, t = self.config.horizon, reference.shape[1]
        parts = []
        for start in range(0, t, n):
            pos, vel = self._once(windows, reference[:, start : start + n], gains, delta)
            parts.append((pos, vel))
            if start + n < t:
                windows = self._rows_after(
                    windows[:, -1], pos, vel, reference[:, start + n - len(windows[0]) + 1 :], gains
                )
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(p, 1) for p in zip(*parts, strict=True))

    def _rows_after(self, row: np.ndarray, pos, vel, reference, gains) -> np.ndarray:
        """The last H rows of a forecast horizon as a window holds them: row (B, Σd) at its start;
        the hand's columns from the forecast, the rest moved by the kinematics (models/horizon.py);
        the force of each row from its step of the plan (`reference` from the first of these rows)."""
        c = self.config
        h, n = c.window, pos.shape[1]
        ds = c.row_dim - 2 * c.human_dim
        steps = np.arange(n - h + 1, n + 1)  # rows at t+j: the hand forecast at step j − 1
        u = np.concatenate([pos[:, steps - 1], vel[:, steps - 1]], -1)
        state = np.einsum("bs,jsr->bjr", row[:, :ds], self._powers[steps]) + u @ self._hand + self._origin
        b = len(row)
        force = guidance_force(
            reference[:, :h].reshape(b * h, -1),
            pos[:, steps - 1].reshape(b * h, -1),
            vel[:, steps - 1].reshape(b * h, -1),
            np.repeat(gains, h, 0),
        ).reshape(b, h, -1)
        return np.concatenate([state, force, pos[:, steps - 1]], -1).astype(np.float32)

    def _once(self, windows: np.ndarray, reference: np.ndarray, gains: np.ndarray, delta: np.ndarray):
        c, kin = self.config, self.kinematics
        k, t, dh = reference.shape
        padded = reference.astype(np.float32)
        if t < c.horizon:  # a shorter plan: its last reference held, the answer cut
            padded = np.concatenate([padded, np.repeat(padded[:, -1:], c.horizon - t, 1)], 1)
        x, hand, _, cv = plan_features(self.stats, kin, windows.astype(np.float32), padded, gains.astype(np.float32))
        person = np.broadcast_to(np.asarray(delta, np.float32) @ self._person, (k, c.person_rank))
        (w0, b0), (w1, b1), (w2, b2) = self._layers
        z = np.maximum(np.concatenate([x, person], 1) @ w0 + b0, 0.0)
        z = np.maximum(z @ w1 + b1, 0.0)
        out = (z @ w2 + b2).reshape(k, c.horizon, dh)
        pos, prev = positions_from(self.stats, out, hand, cv)
        pos = np.ascontiguousarray(pos[:, :t])  # a shorter plan's: contiguous, as JSON and bytes need it
        return pos, (pos - prev[:, :t]) / kin.dt

    @property
    def version(self) -> str:
        return self.info.get("model_version", "")

    @property
    def base_version(self) -> str:
        """The served model whose person vectors (δ) this forecaster reads."""
        return self.info.get("training", {}).get("base_model_version", "")

    @property
    def max_steps(self) -> int:
        return steps_of(self.info)

    def region(self, steps: int, scale: float) -> dict | None:
        """The region of each of `steps` steps: the hand lies within `radius[k]` (raw units, a disc
        around the forecast position) with probability `level`; `scale` is the person's RMS one-step
        support error (NaN: the calibration's median person). None where uncalibrated."""
        r = self.regions
        if not r:
            return None
        level = r["default_level"]
        if not np.isfinite(scale) or scale <= 0:
            scale = r["population_scale"]
        q = np.asarray(r["quantiles"][f"{level:g}"], np.float64)[:steps]
        return {"level": level, "radius": q * scale}


METHOD = "plan_forecaster"


def steps_of(doc: dict) -> int:
    """The most steps a plan forecaster answers, from its JSON: those its regions were calibrated
    for (a forecast past its trained horizon goes on from its own rows), else its horizon."""
    regions = doc.get("regions")
    return len(next(iter(regions["quantiles"].values()))) if regions else doc["plan_net"]["horizon"]


def save(stem, net: PlanNet, stats: PlanStats, kin: Kinematics, training: dict, regions: dict | None = None) -> str:
    """NAME.safetensors + NAME.json (the checkpoint contract); returns the model version."""
    doc = {
        "method": METHOD,
        "plan_net": asdict(net.config),
        "stats": stats.to_dict(),
        "kinematics": kin.to_dict(),
        "training": training,
        "regions": regions,
    }
    return write(stem, net.state_dict(), doc)


def load(stem) -> PlanForecaster:
    """The forecaster (its JSON in `info`); the weights must match the digest the JSON records."""
    doc = describe(stem)
    if doc.get("method") != METHOD:
        raise CheckpointError(f"{stem}: method {doc.get('method')!r}, not a plan forecaster ({METHOD})")
    weights, _ = paths(stem)
    if digest(weights) != doc["weights_sha256"]:
        raise CheckpointError(f"{weights}: its digest is not the one its JSON records")
    try:
        net = PlanNet(PlanConfig(**doc["plan_net"]))
        net.load_state_dict(load_file(str(weights)))
        stats = PlanStats.from_dict(doc["stats"])
        kin = Kinematics.from_dict(doc["kinematics"])
        if doc.get("regions"):  # what `region` reads, checked once here rather than on a request
            r = doc["regions"]
            np.asarray(r["quantiles"][f"{r['default_level']:g}"], np.float64)
            float(r["population_scale"])
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise CheckpointError(f"{stem}: {e}") from e
    net.eval()
    return PlanForecaster(net, stats, kin, doc)
