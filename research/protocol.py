"""The paper's evaluation protocol (§IV-B) for one set of users: support and query from different
episodes, MSE of the next position in normalized units."""

import numpy as np
import torch

from models.metrics import target_mse, zero_velocity_mse
from models.networks import FastAdaptNet
from models.normalization import Normalizer
from research.sampling import UserBatches


def population_prediction(net: FastAdaptNet, query) -> torch.Tensor:
    """The shared prediction: φ = 0 where the network has an embedding."""
    p = net.predictor
    phi = torch.zeros(1, p.embedding_dim, device=query.xs.device) if p.embedding_dim else None
    with torch.no_grad():
        return p(query.xs, query.xr, query.xh, phi)


def evaluate_users(
    method,
    net,
    norm: Normalizer,
    data: UserBatches,
    users,
    rng: np.random.Generator,
    n_support: int = 1000,
    n_query: int = 1000,
    repeats: int = 1,
) -> dict:
    """Mean over users (and `repeats` draws per user) of adapted, population and zero-velocity MSE."""
    scale = norm.target_to_position_scale()
    per_user = []
    for u in users:
        rows = [evaluate_one(method, net, data, u, rng, n_support, n_query, scale) for _ in range(repeats)]
        per_user.append({"user": int(u), **{k: float(np.mean([r[k] for r in rows])) for k in rows[0]}})
    keys = ("adapted_mse", "population_mse", "zero_velocity_mse")
    return {**{k: float(np.mean([r[k] for r in per_user])) for k in keys}, "per_user": per_user}


def evaluate_one(method, net, data: UserBatches, user, rng, n_support, n_query, scale) -> dict:
    s_idx, q_idx = data.episode_split(user, n_support, n_query, rng)
    support, query = data.data.index(s_idx), data.data.index(q_idx)
    adapted = method.predict_adapted(net, support, query, user=user)
    pop = population_prediction(net, query)
    d = data.raw
    return {
        "adapted_mse": target_mse(adapted, query.target, scale),
        "population_mse": target_mse(pop, query.target, scale),
        "zero_velocity_mse": zero_velocity_mse(d.human[q_idx], d.next_human[q_idx], data.norm.std["human"]),
    }
