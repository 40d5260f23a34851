"""What every method provides to training and evaluation."""

import numpy as np
import torch

from models.networks import FastAdaptNet, NetConfig
from models.normalization import Batch
from research.methods.config import MethodConfig


class Method:
    name = "base"
    uses_embedding = True
    uses_init_net = True
    checkpoint_of: str | None = None  # another method whose trained model this one evaluates
    adapts = True  # False: the support batch changes nothing (the fixed supervised model)

    def __init__(self, cfg: MethodConfig):
        self.cfg = cfg

    def build(self, net_cfg: NetConfig) -> FastAdaptNet:
        return FastAdaptNet(net_cfg, use_embedding=self.uses_embedding, use_init_net=self.uses_init_net)

    def prepare(self, data) -> None:
        """Hook before training or evaluation on `data` (the oracle reads the true parameters)."""

    def begin_step(self, step: int, steps: int) -> None:
        """Hook before meta-update `step` of `steps` (a method whose training has phases)."""

    def sample(self, data, users: np.ndarray, rng: np.random.Generator) -> tuple[Batch, Batch]:
        chosen = rng.choice(users, min(self.cfg.k_users, len(users)), replace=False)
        return data.random_pairs(chosen, self.cfg.n_support, self.cfg.n_query, rng)

    def meta_loss(self, net: FastAdaptNet, support: Batch, query: Batch) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError

    def predict_adapted(self, net: FastAdaptNet, support: Batch, query: Batch, user: int | None = None) -> torch.Tensor:
        """Adapt on one user's support (B, ·) and predict their query, in target units."""
        raise NotImplementedError
