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


def adapt_embedding(p, h, target, phi, cfg: AdaptConfig, create_graph: bool = False) -> torch.Tensor:
    """Refine φ (..., 1, E) of prediction network `p` on the support trunk h (..., B, H) and target
    (..., B, dh).

    The users along the leading axes are independent: each user's gradient is their own. With
    create_graph the result stays differentiable in θ (and in φ's initialization), which
    meta-training needs (second order); without it no graph is built at all.
    """
    with torch.set_grad_enabled(create_graph and torch.is_grad_enabled()):
        a = p.head_input(h)
        w_phi = p.integrate2.weight[:, -p.embedding_dim :]
        lr = cfg.lr
        for _ in range(cfg.steps):
            phi = phi - lr * embedding_gradient(p, a, w_phi, phi, target)
            lr *= cfg.decay
    return phi


def embedding_gradient(p, a, w_phi, phi, target) -> torch.Tensor:
    """d mse(head(h, φ), target) / dφ per user, written out: the same arithmetic autograd would do,
    as plain differentiable ops, so the meta-gradient differentiates it once instead of building
    a double-backward graph (half of a meta-update's time went there)."""
    r = torch.relu(a + phi @ w_phi.T)
    d_out = (p.out(r) - target) * (2.0 / (target.shape[-1] * target.shape[-2]))
    # ReLU's derivative as autograd applies it (one fused, differentiable op): zero where r is 0.
    d_z = torch.ops.aten.threshold_backward(d_out @ p.out.weight, r, 0.0)
    return d_z.sum(-2, keepdim=True) @ w_phi


def embed(net, support, cfg: AdaptConfig, create_graph: bool = False):
    """UE initialization, then UE adaptation, on a support batch of a FastAdaptNet.

    Returns the support's trunk h (φ-independent), φ from the initialization network and the
    adapted φ′.
    """
    p = net.predictor
    f = p.features(support.xs, support.xr, support.xh)
    h = p.trunk_from_features(f)
    phi0 = net.initial_embedding(f, support.xh, support.y)
    return h, phi0, adapt_embedding(p, h, support.target, phi0, cfg, create_graph=create_graph)


def adapt_bias(p, a, target, cfg: AdaptConfig) -> torch.Tensor:
    """A person's offset δ (1, hidden) of the bias of integrating layer 2, for a network without φ:
    `cfg.steps` SGD steps from zero on the support's mean squared error, a (B, hidden) being
    `p.head_input` of the support (W₂ h + b, computed once). The same steps as fine-tuning that
    one bias of the network (research/methods/reptile.py, ReptileBias)."""
    delta = torch.zeros(1, a.shape[-1], dtype=a.dtype)
    lr = cfg.lr
    for _ in range(cfg.steps):
        with torch.enable_grad():
            d = delta.requires_grad_(True)
            loss = ((p.out(torch.relu(a + d)) - target) ** 2).mean()
            (grad,) = torch.autograd.grad(loss, d)
        delta = (d - lr * grad).detach()
        lr *= cfg.decay
    return delta
