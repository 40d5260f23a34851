import numpy as np
import torch

from models.adaptation import AdaptConfig, adapt_embedding, mse
from models.api import Model
from models.networks import FastAdaptNet, NetConfig
from models.normalization import Batch


def _support(d, user, n=400):
    rows = np.flatnonzero(d.user == user)[:n]
    return d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows]


def test_adaptation_lowers_the_support_loss(trained, small_dataset):
    model = Model(trained)
    for user in (4, 5):  # one training user, one validation user
        phi, report = model.adapt(*_support(small_dataset, user))
        assert phi.shape == (32,) and np.all(np.isfinite(phi))
        assert report.support_mse_after < report.support_mse_before
        assert report.n_support == 400


def _tiny(seed=0):
    torch.manual_seed(seed)
    cfg = NetConfig(3, 2, 2, embedding_dim=4, state_width=5, robot_width=3, human_width=3, hidden=6, encoder_hidden=6)
    net = FastAdaptNet(cfg).double()
    g = torch.Generator().manual_seed(seed + 1)

    def batch(k, b):
        t = lambda d: torch.randn(k, b, d, generator=g, dtype=torch.float64)  # noqa: E731
        return Batch(t(3), t(2), t(2), t(2), t(2))

    return net, batch(2, 7), batch(2, 7)


def _meta_loss(net, support, query, first_order=False):
    cfg = AdaptConfig(steps=3, lr=0.3, decay=0.8)
    p = net.predictor
    f = p.features(support.xs, support.xr, support.xh)
    h = p.trunk_from_features(f)
    phi0 = net.initial_embedding(f, support.xh, support.y)
    phi = adapt_embedding(p, h, support.target, phi0, cfg, create_graph=not first_order)
    return mse(p(query.xs, query.xr, query.xh, phi), query.target).mean()


def test_theta_gets_the_second_order_gradient_through_the_inner_loop():
    net, support, query = _tiny()
    w = net.predictor.integrate2.weight  # a θ that the inner loop differentiates through
    (auto,) = torch.autograd.grad(_meta_loss(net, support, query), w)
    numeric = torch.zeros_like(w)
    eps = 1e-6
    picked = [(0, 0), (1, 3), (2, 7), (5, 9)]
    for idx in picked:
        w.data[idx] += eps
        up = _meta_loss(net, support, query).item()
        w.data[idx] -= 2 * eps
        down = _meta_loss(net, support, query).item()
        w.data[idx] += eps
        numeric[idx] = (up - down) / (2 * eps)
    for idx in picked:
        assert abs(auto[idx] - numeric[idx]) < 1e-7 * max(1.0, abs(numeric[idx]))
    # A first-order approximation (no graph through the inner steps) gets it measurably wrong.
    (first,) = torch.autograd.grad(_meta_loss(net, support, query, first_order=True), w)
    assert max(abs(first[i] - numeric[i]) for i in picked) > 1e-6


def test_initialization_network_ignores_the_order_of_support_pairs():
    net, support, _ = _tiny(3)
    p = net.predictor
    phi = net.initial_embedding(p.features(support.xs, support.xr, support.xh), support.xh, support.y)
    perm = torch.randperm(7)
    s = support.index((slice(None), perm))
    phi_perm = net.initial_embedding(p.features(s.xs, s.xr, s.xh), s.xh, s.y)
    assert torch.allclose(phi, phi_perm, atol=1e-12)
    assert not torch.allclose(phi[0], phi[1])  # and it does depend on the data


def test_zero_embedding_gives_the_population_prediction_and_folding_is_exact(trained, small_dataset):
    model = Model(trained)
    s, r, h, nxt = _support(small_dataset, 2, 50)
    phi, _ = model.adapt(s, r, h, nxt)
    folded = model.folded()
    for emb in (model.zero_embedding(), phi):
        torch_pred = model.predict(emb, s, r, h)
        np_pred = folded.predict(folded.bias_for(emb), s, r, h)
        assert np.allclose(torch_pred, np_pred, atol=1e-6)
    assert not np.allclose(model.predict(phi, s, r, h), model.predict(model.zero_embedding(), s, r, h))
    one = folded.predict(folded.bias_for(phi), s[0], r[0], h[0])
    assert one.shape == (2,) and np.allclose(one, model.predict(phi, s[:1], r[:1], h[:1])[0], atol=1e-6)


def test_the_written_out_embedding_gradient_is_autograds():
    from models.adaptation import embedding_gradient

    net, support, _ = _tiny()
    p = net.predictor
    h = p.trunk(support.xs, support.xr, support.xh)
    phi = torch.randn(2, 1, 4, dtype=torch.float64, requires_grad=True)
    (auto,) = torch.autograd.grad(mse(p.head(h, phi), support.target).sum(), phi)
    written = embedding_gradient(p, p.head_input(h), p.integrate2.weight[:, -4:], phi, support.target)
    assert torch.allclose(written, auto, rtol=1e-10, atol=1e-12)
