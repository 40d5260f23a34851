"""UE adaptation (Algorithm 1, inner loop): a few SGD steps on φ alone, with a decaying rate."""

from dataclasses import asdict, dataclass

import torch


@dataclass
class AdaptConfig:
    steps: int = 5
    lr: float = 0.05
    decay: float = 0.9  # the inner rate is multiplied by this after every step

    def to_dict(self) -> dict:
        return asdict(self)


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over samples and output dims, per leading index (e.g. per user)."""
    return ((pred - target) ** 2).mean(dim=(-1, -2))


def adapt_embedding(head, h, target, phi, cfg: AdaptConfig, create_graph: bool = False) -> torch.Tensor:
    """Refine φ (..., 1, E) on the support trunk h (..., B, H) and target (..., B, dh).

    The users along the leading axes are independent, so the gradient of the summed losses gives
    each user's own gradient in one backward pass. With create_graph the result stays
    differentiable in θ (and in φ's initialization), which meta-training needs (second order).
    """
    if not phi.requires_grad:
        phi = phi.detach().requires_grad_(True)
    lr = cfg.lr
    for _ in range(cfg.steps):
        loss = mse(head(h, phi), target).sum()
        (grad,) = torch.autograd.grad(loss, phi, create_graph=create_graph)
        phi = phi - lr * grad
        lr *= cfg.decay
    return phi


def embed(net, support, cfg: AdaptConfig, create_graph: bool = False):
    """UE initialization, then UE adaptation, on a support batch of a FastAdaptNet.

    Returns the support's trunk h (φ-independent), φ from the initialization network and the
    adapted φ′.
    """
    p = net.predictor
    f = p.features(support.xs, support.xr, support.xh)
    h = p.trunk_from_features(f)
    phi0 = net.initial_embedding(f, support.y)
    return h, phi0, adapt_embedding(p.head, h, support.target, phi0, cfg, create_graph=create_graph)
