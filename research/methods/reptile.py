"""Reptile (Nichol et al. 2018): SGD on each user's batch, then move θ toward the average of the
adapted weights. The move θ − mean(θ′) is handed to Adam as the gradient (first order)."""

import torch

from research.methods.functional import live_params, sgd_steps
from research.methods.maml import MAML


class Reptile(MAML):
    name = "reptile"

    def meta_loss(self, net, support, query):
        p = net.predictor
        theta = dict(p.named_parameters())
        moves = {n: torch.zeros_like(v) for n, v in theta.items()}
        k, a = support.xs.shape[0], self.cfg.train_adapt
        for i in range(k):  # 5 users of 200 samples; each user's batch is support and query together
            b = support.index(i).concat(query.index(i))
            adapted = sgd_steps(p, live_params(p), list(theta), b, a.steps, a.lr, False)
            for n in theta:
                moves[n] += (theta[n].detach() - adapted[n].detach()) / k
        # A surrogate whose gradient in θ equals the Reptile move.
        loss = sum((theta[n] * moves[n]).sum() for n in theta)
        return loss, {"move": float(sum(m.norm() ** 2 for m in moves.values()) ** 0.5)}
