"""Reptile (Nichol et al. 2018): SGD on each user's batch, then move θ toward the average of the
adapted weights. The move θ − mean(θ′) is handed to Adam as the gradient (first order), so the
outer step is Adam's, not the paper's plain interpolation θ ← θ + ε(mean(θ′) − θ).

`ReptileBias` is Reptile's training with a per-person vector of 128 floats at evaluation and
serving: SGD on the bias of integrating layer 2 alone, the vector `models/folded.py` serves per
person (there it is W_φ φ + b; here it is b + δ, δ the person's state)."""

import torch

from research.methods.functional import live_params, sgd_steps
from research.methods.maml import MAML

PERSONAL_BIAS = "integrate2.bias"


def reptile_moves(p, support, query, steps: int, lr: float) -> dict:
    """θ − θ′ averaged over the K users of (K, B, ·) batches, θ′ after `steps` SGD steps on each
    user's support and query together."""
    theta = dict(p.named_parameters())
    moves = {n: torch.zeros_like(v) for n, v in theta.items()}
    k = support.xs.shape[0]
    for i in range(k):
        b = support.index(i).concat(query.index(i))
        adapted = sgd_steps(p, live_params(p), list(theta), b, steps, lr, False)
        for n in theta:
            moves[n] += (theta[n].detach() - adapted[n].detach()) / k
    return moves


class Reptile(MAML):
    name = "reptile"

    def meta_loss(self, net, support, query):
        p, a = net.predictor, self.cfg.train_adapt
        moves = reptile_moves(p, support, query, a.steps, a.lr)  # 5 users of 200 + 200 samples
        # A surrogate whose gradient in θ equals the Reptile move.
        loss = sum((v * moves[n]).sum() for n, v in p.named_parameters())
        return loss, {"move": float(sum(m.norm() ** 2 for m in moves.values()) ** 0.5)}


class ReptileBias(Reptile):
    """Reptile's weights; a person adapts the bias of integrating layer 2 only (config.py: its rate)."""

    name = "reptile_bias"
    checkpoint_of = "reptile"

    def adapted_names(self, params):
        return [PERSONAL_BIAS]
