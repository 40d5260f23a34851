"""Normalization lives inside the model: statistics from training users only, stored in the
checkpoint, raw units in and out of every public function."""

from dataclasses import dataclass

import numpy as np
import torch

TARGETS = ("residual", "position")


@dataclass
class Batch:
    """Normalized tensors with leading shape (..., B)."""

    xs: torch.Tensor
    xr: torch.Tensor
    xh: torch.Tensor
    y: torch.Tensor  # next position, normalized like `human` (what θh encodes)
    target: torch.Tensor  # what the network outputs: normalized step or normalized position
    # A known embedding per user (K, 1, E) that replaces adaptation: the oracle's true parameters.
    # Not a per-sample field, so `index` and `concat` leave it out.
    phi: torch.Tensor | None = None

    def fields(self) -> tuple[torch.Tensor, ...]:
        return (self.xs, self.xr, self.xh, self.y, self.target)

    def index(self, idx) -> "Batch":
        return Batch(*(t[idx] for t in self.fields()))

    def concat(self, other: "Batch") -> "Batch":
        """The samples of both batches together (along the sample axis)."""
        return Batch(*(torch.cat([a, b], -2) for a, b in zip(self.fields(), other.fields(), strict=True)))


@dataclass
class Normalizer:
    mean: dict[str, np.ndarray]  # keys: state, robot, human, step
    std: dict[str, np.ndarray]
    target: str = "residual"  # predict the step y - human (better conditioned) or y itself

    @classmethod
    def fit(cls, d, target: str = "residual") -> "Normalizer":
        """Statistics of `d`'s state, robot, human and step (next_human - human) arrays."""
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        groups = {"state": d.state, "robot": d.robot, "human": d.human, "step": d.next_human - d.human}
        mean = {k: v.mean(0, dtype=np.float64) for k, v in groups.items()}
        std = {k: v.std(0, dtype=np.float64) for k, v in groups.items()}
        # A constant column (std 0) is passed through centred rather than divided by zero.
        std = {k: np.where(v > 1e-12, v, 1.0) for k, v in std.items()}
        return cls(mean, std, target)

    def to_dict(self) -> dict:
        return {
            "target": self.target,
            "mean": {k: v.tolist() for k, v in self.mean.items()},
            "std": {k: v.tolist() for k, v in self.std.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(
            {k: np.asarray(v) for k, v in d["mean"].items()},
            {k: np.asarray(v) for k, v in d["std"].items()},
            d["target"],
        )

    def _n(self, key, x):
        return torch.as_tensor(
            ((np.asarray(x, dtype=np.float64) - self.mean[key]) / self.std[key]), dtype=torch.float32
        )

    def inputs(self, state, robot, human) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self._n("state", state), self._n("robot", robot), self._n("human", human)

    def batch(self, state, robot, human, next_human) -> Batch:
        xs, xr, xh = self.inputs(state, robot, human)
        y = self._n("human", next_human)
        if self.target == "residual":
            target = self._n("step", np.asarray(next_human, np.float64) - np.asarray(human, np.float64))
        else:
            target = y
        return Batch(xs, xr, xh, y, target)

    def to_position(self, human, out: torch.Tensor) -> np.ndarray:
        """Network output → next position in raw units."""
        o = out.detach().cpu().numpy().astype(np.float64)
        if self.target == "residual":
            return np.asarray(human, np.float64) + self.mean["step"] + self.std["step"] * o
        return self.mean["human"] + self.std["human"] * o

    def target_to_position_scale(self) -> torch.Tensor:
        """Factor turning an error in target units into one in normalized position units."""
        s = self.std["step"] / self.std["human"] if self.target == "residual" else np.ones_like(self.std["human"])
        return torch.as_tensor(s, dtype=torch.float32)
