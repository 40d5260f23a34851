"""The paper's metric (§IV-B): MSE of the next position in normalized units, i.e. each position
coordinate divided by its standard deviation over the training users."""

import numpy as np
import torch


def position_mse(pred, truth, human_std) -> float:
    """Raw-unit positions (N, dh) → normalized MSE."""
    return float(np.mean(((np.asarray(pred, np.float64) - truth) / human_std) ** 2))


def zero_velocity_mse(human, next_human, human_std) -> float:
    """The zero-velocity baseline: predict that the handle stays where it is."""
    return position_mse(human, next_human, human_std)


def target_mse(pred: torch.Tensor, target: torch.Tensor, to_position: torch.Tensor) -> float:
    """Network outputs against targets (both in target units) → normalized position MSE.
    `to_position` is `Normalizer.target_to_position_scale()`."""
    return float((((pred - target) * to_position.to(pred.device)) ** 2).mean())
