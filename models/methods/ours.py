"""The paper's method (Algorithm 1, eq. 2): UE initialization, UE adaptation, and the meta-update
with λ1 (initialization) and λ2 (bias reduction) terms. Its ablations are switches of it."""

import torch

from models.adaptation import adapt_embedding, mse
from models.methods.base import Method
from models.networks import FastAdaptNet
from models.normalization import Batch


class Ours(Method):
    name = "ours"
    bias_reduction = True

    def embed(self, net: FastAdaptNet, support: Batch, create_graph: bool):
        """UE initialization then adaptation; returns (φ from the initialization, adapted φ′)."""
        p = net.predictor
        f = p.features(support.xs, support.xr, support.xh)
        h = p.trunk_from_features(f)
        phi0 = net.initial_embedding(f, support.y)
        phi = adapt_embedding(p.head, h, support.target, phi0, self.cfg.adapt, create_graph=create_graph)
        return phi0, phi

    def meta_loss(self, net, support, query):
        phi0, phi = self.embed(net, support, create_graph=True)
        query_loss = mse(net.predictor(query.xs, query.xr, query.xh, phi), query.target).mean()
        loss = query_loss
        if net.init_net is not None:
            loss = loss + self.cfg.lambda_init * ((phi.detach() - phi0) ** 2).sum(-1).mean()
        if self.bias_reduction:
            loss = loss + self.cfg.lambda_bias * (phi.mean(0) ** 2).sum()
        return loss, {"query_loss": query_loss.item(), "phi_norm": phi.detach().norm(dim=-1).mean().item()}

    def predict_adapted(self, net, support, query, user=None):
        with torch.enable_grad():
            _, phi = self.embed(net, support, create_graph=False)
        with torch.no_grad():
            return net.predictor(query.xs, query.xr, query.xh, phi.detach())
