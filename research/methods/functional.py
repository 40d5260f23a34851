"""Gradient steps on layer weights (MAML, ANIL, fine-tuning, Reptile) via functional calls."""

import torch
from torch.func import functional_call

from models.adaptation import mse
from models.normalization import Batch


def predict_with(module, params: dict, b: Batch) -> torch.Tensor:
    return functional_call(module, params, (b.xs, b.xr, b.xh))


def sgd_steps(module, params: dict, names: list[str], b: Batch, steps: int, lr: float, create_graph: bool) -> dict:
    """`steps` SGD steps at `lr` on the parameters in `names`; the others stay as given."""
    params = dict(params)
    for _ in range(steps):
        loss = mse(predict_with(module, params, b), b.target).mean()
        grads = torch.autograd.grad(loss, [params[n] for n in names], create_graph=create_graph)
        for n, g in zip(names, grads, strict=True):
            params[n] = params[n] - lr * g
    return params


def live_params(module) -> dict:
    """The module's parameters, made differentiable even when the module is frozen for serving."""
    return {n: (p if p.requires_grad else p.detach().requires_grad_(True)) for n, p in module.named_parameters()}


def fine_tuned_prediction(module, names: list[str], support: Batch, query: Batch, steps: int, lr: float):
    """Take `steps` SGD steps on the support, then predict the query (no graph kept)."""
    with torch.enable_grad():
        params = sgd_steps(module, live_params(module), names, support, steps, lr, create_graph=False)
    with torch.no_grad():
        return predict_with(module, {k: v.detach() for k, v in params.items()}, query)
