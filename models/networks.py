"""The paper's networks (§III-B): a prediction network conditioned on a user embedding φ, and an
initialization network that reads a support batch and proposes φ.

Inputs are normalized tensors with any leading batch shape, e.g. (K users, B samples, dim).
Everything before φ joins (`features`, `trunk`) does not depend on φ, so adaptation computes it
once per support batch and runs only `head` in the inner loop.
"""

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class NetConfig:
    state_dim: int
    robot_dim: int
    human_dim: int
    embedding_dim: int = 32
    state_width: int = 64
    robot_width: int = 32
    human_width: int = 32
    hidden: int = 128  # integrating layers
    encoder_hidden: int = 128  # UE and weight encoders
    window: int = 1  # input rows per block: the last H steps (models/window.py); 1 in the paper

    def to_dict(self) -> dict:
        return asdict(self)


def mlp(sizes: list[int], last_bias: bool = True, last_activation: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        last = i == len(sizes) - 2
        layers.append(nn.Linear(a, b, bias=last_bias or not last))
        if not last or last_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PredictionNet(nn.Module):
    """θs, θr, θh blocks → integrating layer 1 → [·; φ] → integrating layer 2 → output."""

    def __init__(self, c: NetConfig, use_embedding: bool = True):
        super().__init__()
        self.config = c
        self.embedding_dim = c.embedding_dim if use_embedding else 0
        self.state_block = mlp([c.state_dim * c.window, c.state_width, c.state_width])
        self.robot_block = mlp([c.robot_dim * c.window, c.robot_width, c.robot_width])
        self.human_block = mlp([c.human_dim * c.window, c.human_width, c.human_width])
        self.integrate1 = nn.Linear(c.state_width + c.robot_width + c.human_width, c.hidden)
        self.integrate2 = nn.Linear(c.hidden + self.embedding_dim, c.hidden)
        self.out = nn.Linear(c.hidden, c.human_dim)

    def features(self, xs, xr, xh) -> torch.Tensor:
        return torch.cat([self.state_block(xs), self.robot_block(xr), self.human_block(xh)], -1)

    def trunk(self, xs, xr, xh) -> torch.Tensor:
        return torch.relu(self.integrate1(self.features(xs, xr, xh)))

    def trunk_from_features(self, f) -> torch.Tensor:
        return torch.relu(self.integrate1(f))

    def head_input(self, h: torch.Tensor) -> torch.Tensor:
        """The φ-independent part of integrating layer 2, W_h h + b: adaptation computes it once
        per support batch, so an inner step costs a (B, hidden) add instead of a matmul."""
        w = self.integrate2.weight
        return F.linear(h, w[:, : w.shape[1] - self.embedding_dim], self.integrate2.bias)

    def head_from_input(self, a: torch.Tensor, phi: torch.Tensor | None = None) -> torch.Tensor:
        """a (..., B, hidden) from `head_input`; phi (..., 1, E) broadcast over its user's B samples
        (None: φ = 0, the population prediction)."""
        if self.embedding_dim and phi is not None:
            a = a + phi @ self.integrate2.weight[:, -self.embedding_dim :].T
        return self.out(torch.relu(a))

    def head(self, h: torch.Tensor, phi: torch.Tensor | None = None) -> torch.Tensor:
        """Integrating layer 2 on [h; φ], then the output layer."""
        return self.head_from_input(self.head_input(h), phi)

    def forward(self, xs, xr, xh, phi=None):
        return self.head(self.trunk(xs, xr, xh), phi)


class InitNet(nn.Module):
    """φ = softmax(weight encoder) · UE encoder, over the support pairs (order does not matter)."""

    def __init__(self, c: NetConfig):
        super().__init__()
        n_in = c.state_width + c.robot_width + 2 * c.human_width  # x's features and θh(y)
        h = c.encoder_hidden
        # No bias on the UE encoder's last layer: users need no common offset (paper §III-B).
        self.ue_encoder = mlp([n_in, h, h, c.embedding_dim], last_bias=False, last_activation=False)
        self.weight_encoder = mlp([n_in, h // 2, h // 2, 1], last_activation=False)

    def forward(self, pair_features: torch.Tensor) -> torch.Tensor:
        """pair_features (..., B, n_in) → φ (..., 1, E)."""
        candidates = self.ue_encoder(pair_features)
        weights = torch.softmax(self.weight_encoder(pair_features), dim=-2)
        return weights.transpose(-1, -2) @ candidates


class FastAdaptNet(nn.Module):
    """All shared parameters θ: the prediction network and (optionally) the initialization network."""

    def __init__(self, c: NetConfig, use_embedding: bool = True, use_init_net: bool = True):
        super().__init__()
        self.config = c
        self.predictor = PredictionNet(c, use_embedding)
        self.init_net = InitNet(c) if (use_embedding and use_init_net) else None

    def initial_embedding(self, features: torch.Tensor, xh: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """UE initialization from the support's x features and its normalized next positions y.
        θh reads y as it reads a human window: the input window shifted on by one step."""
        lead = features.shape[:-2]
        if self.init_net is None:
            return torch.zeros(*lead, 1, self.config.embedding_dim, dtype=features.dtype, device=features.device)
        after = torch.cat([xh[..., self.config.human_dim :], y], -1)
        pairs = torch.cat([features, self.predictor.human_block(after)], -1)
        return self.init_net(pairs)
