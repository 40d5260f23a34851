"""MAML + MRN, i.e. PAML (Gui et al. 2018): MAML, plus a model-regression network (Wang et al.
2016) that maps the few-shot adapted last layer toward the one adapted on many shots.

Here "many shots" is the user's support and query together (twice the data), and the MRN is a
residual linear map on the last layer's adaptation displacement, initialized at identity."""

import torch
from torch import nn

from models.adaptation import mse
from models.networks import FastAdaptNet, NetConfig
from research.methods.functional import live_params, predict_with, sgd_steps
from research.methods.maml import MAML

MRN_WEIGHT = 1.0  # weight of the regression loss beside the query loss


class MRNNet(FastAdaptNet):
    def __init__(self, c: NetConfig):
        super().__init__(c, use_embedding=False)
        n = c.human_dim * (c.hidden + 1)
        self.mrn = nn.Linear(n, n)
        nn.init.zeros_(self.mrn.weight)
        nn.init.zeros_(self.mrn.bias)


class MAMLMRN(MAML):
    name = "maml_mrn"

    def build(self, net_cfg):
        return MRNNet(net_cfg)

    def regress(self, net, base: dict, adapted: dict) -> dict:
        """Last layer after MRN: w + Δ + MRN(Δ), where Δ is the few-shot displacement."""
        delta = torch.cat([(adapted[n] - base[n]).reshape(-1) for n in ("out.weight", "out.bias")])
        moved = delta + net.mrn(delta)
        w_shape, b_shape = base["out.weight"].shape, base["out.bias"].shape
        out = dict(adapted)
        out["out.weight"] = base["out.weight"] + moved[: w_shape.numel()].reshape(w_shape)
        out["out.bias"] = base["out.bias"] + moved[w_shape.numel() :].reshape(b_shape)
        return out

    def meta_loss(self, net, support, query):
        s, q = support.index(0), query.index(0)
        p, a = net.predictor, self.cfg.train_adapt
        base = live_params(p)
        few = sgd_steps(p, base, list(base), s, a.steps, a.lr, create_graph=True)
        regressed = self.regress(net, base, few)
        many = sgd_steps(p, base, list(base), s.concat(q), a.steps, a.lr, create_graph=False)
        reg = sum(((regressed[n] - many[n].detach()) ** 2).sum() for n in ("out.weight", "out.bias"))
        query_loss = mse(predict_with(p, regressed, q), q.target).mean()
        return query_loss + MRN_WEIGHT * reg, {"query_loss": query_loss.item()}

    def predict_adapted(self, net, support, query, user=None):
        p, a = net.predictor, self.cfg.adapt
        with torch.enable_grad():
            base = live_params(p)
            few = sgd_steps(p, base, list(base), support, a.steps, a.lr, create_graph=False)
        with torch.no_grad():
            regressed = self.regress(
                net, {k: v.detach() for k, v in base.items()}, {k: v.detach() for k, v in few.items()}
            )
            return predict_with(p, regressed, query)
