"""The horizon table's cells: every forecaster on people it never saw, per person.

For each person: a support of two whole episodes (the registration), the vector each model adapts
from it, then every planned segment of their other episodes forecast from its first row over the
segment (50 steps), and every counterfactual pair of the pairs dataset forecast under both plans.
ADE and FDE at 5, 10, 20 and 50 steps, in millimetres and in the paper's units (normalized by the
training users' spread of the hand); the plan-contrast error ‖(ĥ_A − ĥ_B) − (h_A − h_B)‖ at 20 and
50 steps over the pairs."""

import numpy as np

from models.api import Model
from models.horizon import Kinematics, folded_step, rollout
from models.planned import load as load_planned
from research.data import Dataset
from research.horizon.problems import Problems, ProblemSource, start_rows, support_split
from research.horizon.training import Direct

STEPS = (5, 10, 20, 50)
MM = 1000.0  # the hand is in metres (device frame)


class Rolled:
    """A checkpoint rolled out through the serving path (models/horizon.py, FoldedPredictor).
    `vectors_from`: the checkpoint whose adapted vector it reads (a rollout-tuned model reads its
    base model's), default itself; `hold_force`: the plan-blind rollout."""

    def __init__(self, stem, kin: Kinematics, vectors_from=None, hold_force: bool = False):
        self.model = Model(stem)
        self.adapter = Model(vectors_from) if vectors_from else self.model
        self.folded, self.kin, self.hold_force = self.model.folded(), kin, hold_force
        c = self.model.dims
        self.mats = kin.matrices(c["state"], c["human"])

    def person(self, d: Dataset, rows: np.ndarray):
        phi, _ = self.adapter.adapt(
            d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows], episode=d.episode[rows]
        )
        return self.folded.bias_for(phi)

    def forecast(self, pr: Problems, bias) -> np.ndarray:
        step = folded_step(self.folded, bias, pr.past, pr.reference.shape[1])
        pos, _ = rollout(
            step, self.kin, self.mats, pr.state, pr.robot, pr.human, pr.reference, pr.gains, self.hold_force
        )
        return pos


class Kinematic:
    """Zero velocity, constant velocity or constant acceleration from the row at t (and the one
    before it, for the acceleration), in the semi-implicit Euler steps of the simulator."""

    def __init__(self, order: int, kin: Kinematics, human_dim: int):
        self.order, self.kin, self.hd = order, kin, human_dim

    def person(self, d, rows):
        return None

    def forecast(self, pr: Problems, _) -> np.ndarray:
        k = np.arange(1, pr.reference.shape[1] + 1)[None, :, None]
        cols = list(self.kin.hand_velocity)
        v = pr.state[:, cols] / self.kin.scale
        out = pr.human[:, None] + np.zeros_like(pr.truth)
        if self.order >= 1:
            out = out + k * v[:, None] * self.kin.dt
        if self.order >= 2:
            prev = pr.past[:, -1, cols] / self.kin.scale
            a = (v - prev) / self.kin.dt
            out = out + a[:, None] * self.kin.dt**2 * k * (k + 1) / 2
        return out


class DirectModel:
    def __init__(self, stem):
        self.direct = Direct.load(stem)

    def person(self, d, rows):
        return None

    def forecast(self, pr: Problems, _) -> np.ndarray:
        return self.direct.forecast(pr)


def errors(pred: np.ndarray, truth: np.ndarray, human_std: np.ndarray) -> dict:
    """ADE and FDE at each of STEPS, means over the problems, in mm and in normalized units."""
    dist_mm = np.linalg.norm(pred - truth, axis=-1) * MM
    dist_n = np.linalg.norm((pred - truth) / human_std, axis=-1)
    out = {}
    for s in STEPS:
        if s > truth.shape[1]:
            continue
        out[f"ade{s}_mm"] = float(dist_mm[:, :s].mean())
        out[f"fde{s}_mm"] = float(dist_mm[:, s - 1].mean())
        out[f"ade{s}"] = float(dist_n[:, :s].mean())
        out[f"fde{s}"] = float(dist_n[:, s - 1].mean())
    return out


def pair_starts(pairs: Dataset, user: int) -> tuple[np.ndarray, np.ndarray]:
    """The first planned rows of each twin A (even episode) and its twin B (the next episode)."""
    rows = np.flatnonzero(pairs.user == user)
    first = start_rows(pairs, 1, rows, first_only=True)
    ep = pairs.episode[first]
    a, b = first[ep % 2 == 0], first[ep % 2 == 1]
    by_ep = dict(zip(pairs.episode[b], b, strict=True))
    keep = [i for i, e in enumerate(pairs.episode[a]) if e + 1 in by_ep]
    return a[keep], np.array([by_ep[pairs.episode[a][i] + 1] for i in keep])


def contrast(forecaster, pairs_source: ProblemSource, a_rows, b_rows, bias, horizon: int) -> dict:
    pa, pb = pairs_source.at(a_rows, horizon), pairs_source.at(b_rows, horizon)
    fa, fb = forecaster.forecast(pa, bias), forecaster.forecast(pb, bias)
    gap = np.linalg.norm((fa - fb) - (pa.truth - pb.truth), axis=-1) * MM
    moved = np.linalg.norm(pa.truth - pb.truth, axis=-1) * MM
    return {
        "contrast20_mm": float(gap[:, 19].mean()),
        "contrast50_mm": float(gap[:, horizon - 1].mean()),
        "outcome_gap50_mm": float(moved[:, horizon - 1].mean()),
    }


def cells(forecasters: dict, plans: Dataset, pairs: Dataset, seed: int, human_std, window: int = 10) -> dict:
    """{method: {user: metrics}} for every forecaster on every person of `plans` (and `pairs`)."""
    horizon = int(plans.meta["plans"]["horizon"])
    src, pair_src = ProblemSource(plans, window), ProblemSource(pairs, window)
    out = {name: {} for name in forecasters}
    for u in plans.users:
        rng = np.random.default_rng([seed, int(u)])
        support, rest = support_split(plans, u, rng)
        pr = src.at(start_rows(plans, horizon, rest, first_only=True), horizon)
        a_rows, b_rows = pair_starts(pairs, u)
        for name, f in forecasters.items():
            bias = f.person(plans, support)
            cell = errors(f.forecast(pr, bias), pr.truth, human_std)
            cell.update(contrast(f, pair_src, a_rows, b_rows, bias, horizon))
            cell["problems"], cell["pairs"] = len(pr), len(a_rows)
            out[name][str(int(u))] = cell
    return out


class Planned:
    """A plan forecaster (models/planned.py): the person is the served window model's vector,
    adapted from the support as `POST /adapt` adapts it; `population`: δ = 0 for everyone."""

    def __init__(self, stem, vectors_from, population: bool = False):
        self.model = load_planned(stem)
        self.adapter, self.population = Model(vectors_from), population

    def person(self, d: Dataset, rows: np.ndarray):
        return self.person_and_scale(d, rows)[0]

    def person_and_scale(self, d: Dataset, rows: np.ndarray) -> tuple[np.ndarray, float]:
        """δ and the region's scale: the RMS of the served model's error on the support (what the
        service stores as the version's support MSE)."""
        phi, report = self.adapter.adapt(
            d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows], episode=d.episode[rows]
        )
        return (np.zeros_like(phi) if self.population else phi), float(np.sqrt(report.support_mse_after))

    def forecast(self, pr: Problems, delta) -> np.ndarray:
        row = np.concatenate([pr.state, pr.robot, pr.human], 1)[:, None]
        return self.model.forecast_each(np.concatenate([pr.past, row], 1), pr.reference, pr.gains, delta)[0]
