"""Reference row the paper could not have: the network is given each simulated user's true
parameters (z-scored) in place of φ. Nothing to adapt; it bounds what adaptation could gain."""

import numpy as np
import torch

from models.adaptation import mse
from models.networks import FastAdaptNet, NetConfig
from models.normalization import Batch
from research.methods.base import Method


class Oracle(Method):
    name = "oracle"
    uses_init_net = False
    _table: dict[int, torch.Tensor] | None = None

    def prepare(self, data) -> None:
        records = data.raw.meta.get("true_user_params")
        if not records:
            raise ValueError("the oracle needs a simulated dataset (meta.true_user_params)")
        keys = sorted(records[0])
        table = np.array([[float(r[k]) for k in keys] for r in records])
        table = (table - table.mean(0)) / np.where(table.std(0) > 0, table.std(0), 1.0)
        self._table = {u: torch.as_tensor(table[u], dtype=torch.float32).reshape(1, -1) for u in range(len(table))}

    def build(self, net_cfg: NetConfig) -> FastAdaptNet:
        cfg = NetConfig(**{**net_cfg.to_dict(), "embedding_dim": next(iter(self._table.values())).shape[-1]})
        return FastAdaptNet(cfg, use_embedding=True, use_init_net=False)

    def sample(self, data, users, rng) -> tuple[Batch, Batch]:
        chosen = rng.choice(users, min(self.cfg.k_users, len(users)), replace=False)
        support, query = data.random_pairs(chosen, self.cfg.n_support, self.cfg.n_query, rng)
        query.phi = torch.stack([self._table[int(u)] for u in chosen]).to(query.xs.device)  # (K, 1, P)
        return support, query

    def meta_loss(self, net, support, query):
        pred = net.predictor(query.xs, query.xr, query.xh, query.phi)
        return mse(pred, query.target).mean(), {}

    def predict_adapted(self, net, support, query, user=None):
        with torch.no_grad():
            return net.predictor(query.xs, query.xr, query.xh, self._table[int(user)].to(query.xs.device))
