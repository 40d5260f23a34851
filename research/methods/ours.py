"""The paper's method (Algorithm 1, eq. 2): UE initialization, UE adaptation, and the meta-update
with λ1 (initialization) and λ2 (bias reduction) terms. Its ablations are switches of it."""

import torch

from models.adaptation import AdaptConfig, embed, mse
from research.methods.base import Method
from research.methods.config import config_for
from research.methods.reptile import reptile_moves


class Ours(Method):
    name = "ours"
    bias_reduction = True
    as_written = False  # True: the slow reference formulation below (the speed benchmark's baseline)

    def meta_loss(self, net, support, query):
        if self.as_written:
            phi0, phi = embed_as_written(net, support, self.cfg.train_adapt)
            pred = head_as_written(net.predictor, net.predictor.trunk(query.xs, query.xr, query.xh), phi)
        else:
            _, phi0, phi = embed(net, support, self.cfg.train_adapt, create_graph=True)
            pred = net.predictor(query.xs, query.xr, query.xh, phi)
        query_loss = mse(pred, query.target).mean()
        loss = query_loss
        if net.init_net is not None:
            loss = loss + self.cfg.lambda_init * ((phi.detach() - phi0) ** 2).sum(-1).mean()
        if self.bias_reduction:
            loss = loss + self.cfg.lambda_bias * (phi.mean(0) ** 2).sum()
        return loss, {"query_loss": query_loss.item(), "phi_norm": phi.detach().norm(dim=-1).mean().item()}

    def predict_adapted(self, net, support, query, user=None):
        with torch.no_grad():
            _, _, phi = embed(net, support, self.cfg.adapt)
            return net.predictor(query.xs, query.xr, query.xh, phi)


def head_as_written(p, h, phi):
    """Integrating layer 2 on the concatenation [h; φ], as the paper draws it."""
    return p.out(torch.relu(p.integrate2(torch.cat([h, phi.expand(*h.shape[:-1], phi.shape[-1])], -1))))


def embed_as_written(net, support, cfg: AdaptConfig):
    """UE initialization and adaptation the direct way: the concatenated head each step and
    autograd's gradient with its double-backward graph. `models.adaptation.embed` computes the
    same thing faster; bench/bench_flops.py and the tests compare the two."""
    p = net.predictor
    f = p.features(support.xs, support.xr, support.xh)
    h = p.trunk_from_features(f)
    phi0 = phi = net.initial_embedding(f, support.xh, support.y)
    if not phi.requires_grad:  # no initialization network: φ starts at a constant zero
        phi = phi.requires_grad_(True)
    lr = cfg.lr
    for _ in range(cfg.steps):
        loss = mse(head_as_written(p, h, phi), support.target).sum()
        (grad,) = torch.autograd.grad(loss, phi, create_graph=True)
        phi = phi - lr * grad
        lr *= cfg.decay
    return phi0, phi


class OursFromReptile(Ours):
    """Ours whose predictor starts from Reptile's weights: the first `reptile_start` of the
    meta-updates train the predictor as Reptile does (φ = 0, Reptile's inner rate and users per
    update), the rest as Algorithm 1. One training run, the same budget of meta-updates."""

    name = "ours_from_reptile"
    _as_reptile = False

    def begin_step(self, step, steps):
        self._as_reptile = step <= self.cfg.reptile_start * steps

    def meta_loss(self, net, support, query):
        if not self._as_reptile:
            return super().meta_loss(net, support, query)
        p, a = net.predictor, config_for("reptile").train_adapt
        moves = reptile_moves(p, support, query, a.steps, a.lr)
        loss = sum((v * moves[n]).sum() for n, v in p.named_parameters())
        return loss, {"move": float(sum(m.norm() ** 2 for m in moves.values()) ** 0.5)}
