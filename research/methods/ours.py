"""The paper's method (Algorithm 1, eq. 2): UE initialization, UE adaptation, and the meta-update
with λ1 (initialization) and λ2 (bias reduction) terms. Its ablations are switches of it."""

import torch

from models.adaptation import embed, mse
from research.methods.base import Method


class Ours(Method):
    name = "ours"
    bias_reduction = True

    def meta_loss(self, net, support, query):
        _, phi0, phi = embed(net, support, self.cfg.train_adapt, create_graph=True)
        query_loss = mse(net.predictor(query.xs, query.xr, query.xh, phi), query.target).mean()
        loss = query_loss
        if net.init_net is not None:
            loss = loss + self.cfg.lambda_init * ((phi.detach() - phi0) ** 2).sum(-1).mean()
        if self.bias_reduction:
            loss = loss + self.cfg.lambda_bias * (phi.mean(0) ** 2).sum()
        return loss, {"query_loss": query_loss.item(), "phi_norm": phi.detach().norm(dim=-1).mean().item()}

    def predict_adapted(self, net, support, query, user=None):
        with torch.enable_grad():
            _, _, phi = embed(net, support, self.cfg.adapt)
        with torch.no_grad():
            return net.predictor(query.xs, query.xr, query.xh, phi.detach())
