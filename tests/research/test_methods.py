"""Per-method checks in the style of learn2learn's tests: each method does what its paper says."""

import copy

import numpy as np
import torch

from models.adaptation import mse
from models.networks import FastAdaptNet, NetConfig
from models.normalization import Batch, Normalizer
from research.methods import make
from research.methods.functional import live_params, predict_with
from research.methods.mrn import MRNNet
from research.sampling import UserBatches

CFG = NetConfig(3, 2, 2, embedding_dim=4, state_width=5, robot_width=3, human_width=3, hidden=6, encoder_hidden=6)


def _batch(k, b, seed):
    g = torch.Generator().manual_seed(seed)
    t = lambda d: torch.randn(k, b, d, generator=g, dtype=torch.float64)  # noqa: E731
    return Batch(t(3), t(2), t(2), t(2), t(2))


def _net(cls=FastAdaptNet, **kw):
    torch.manual_seed(0)
    return cls(CFG, **kw).double()


def test_anil_adapts_only_the_last_layer():
    net, anil = _net(use_embedding=False), make("anil")
    before = {n: p.detach().clone() for n, p in net.predictor.named_parameters()}
    after = anil.adapt(net, _batch(1, 9, 1).index(0), create_graph=False)
    for n, p in after.items():
        moved = not torch.equal(p.detach(), before[n])
        assert moved == n.startswith("out."), n


def test_reptile_hands_adam_exactly_its_move():
    net, reptile = _net(use_embedding=False), make("reptile")
    support, query = _batch(3, 8, 2), _batch(3, 8, 3)
    loss, _ = reptile.meta_loss(net, support, query)
    loss.backward()
    a = reptile.cfg.train_adapt
    moves = {n: torch.zeros_like(p) for n, p in net.predictor.named_parameters()}
    for i in range(3):  # plain SGD on each user's batch, written out independently
        user = copy.deepcopy(net.predictor)
        opt = torch.optim.SGD(user.parameters(), lr=a.lr)
        b = support.index(i).concat(query.index(i))
        for _ in range(a.steps):
            opt.zero_grad()
            mse(user(b.xs, b.xr, b.xh), b.target).mean().backward()
            opt.step()
        for (n, p), q in zip(net.predictor.named_parameters(), user.parameters(), strict=True):
            moves[n] += (p.detach() - q.detach()) / 3
    for n, p in net.predictor.named_parameters():
        assert torch.allclose(p.grad, moves[n], atol=1e-12), n


def test_maml_mrn_is_the_identity_at_its_initialization():
    net, paml = _net(MRNNet), make("maml_mrn")
    base = live_params(net.predictor)
    adapted = {n: p + 0.1 * torch.randn_like(p) for n, p in base.items()}
    regressed = paml.regress(net, base, adapted)
    for n in adapted:
        assert torch.equal(regressed[n], adapted[n]), n


def _maml_loss(net, maml, support, query, first_order=False):
    p = net.predictor
    params = maml.adapt(net, support, create_graph=not first_order)
    if first_order:
        params = {n: v.detach().requires_grad_(True) for n, v in params.items()}
    return mse(predict_with(p, params, query), query.target).mean(), params


def test_maml_differentiates_through_its_inner_steps():
    net, maml = _net(use_embedding=False), make("maml")
    s, q = _batch(1, 9, 4).index(0), _batch(1, 9, 5).index(0)
    w = net.predictor.integrate1.weight
    (auto,) = torch.autograd.grad(_maml_loss(net, maml, s, q)[0], w)
    eps = 1e-6
    largest = auto.abs().flatten().argsort()[-3:].tolist()  # entries a dead ReLU does not zero
    picked = [np.unravel_index(j, w.shape) for j in largest]
    for idx in picked:
        w.data[idx] += eps
        up = _maml_loss(net, maml, s, q)[0].item()
        w.data[idx] -= 2 * eps
        down = _maml_loss(net, maml, s, q)[0].item()
        w.data[idx] += eps
        assert abs(auto[idx] - (up - down) / (2 * eps)) < 1e-7
    # The first-order gradient (at the adapted weights, no path through the steps) differs.
    loss, params = _maml_loss(net, maml, s, q, first_order=True)
    (first,) = torch.autograd.grad(loss, params["integrate1.weight"])
    assert (first - auto).abs().max() > 1e-6


def test_the_oracle_is_given_each_users_true_parameters(small_dataset):
    oracle = make("oracle")
    data = UserBatches(small_dataset, Normalizer.fit(small_dataset))
    oracle.prepare(data)
    records = small_dataset.meta["true_user_params"]
    users = small_dataset.users
    _, query = oracle.sample(data, users, np.random.default_rng(0))
    assert query.phi.shape == (oracle.cfg.k_users, 1, len(records[0]))
    net = oracle.build(NetConfig(12, 2, 2, hidden=16))
    q = data.data.index(np.flatnonzero(small_dataset.user == 0)[:20])
    a = oracle.predict_adapted(net, None, q, user=0)
    b = oracle.predict_adapted(net, None, q, user=1)
    assert not torch.allclose(a, b)  # the user's parameters, not the data, tell them apart
    assert torch.equal(a, net.predictor(q.xs, q.xr, q.xh, oracle._table[0]))


def test_the_fast_meta_update_follows_the_loss_curve_of_the_one_as_written(small_dataset):
    """Speed must not change results: from one seed and the same batches, the written-out inner
    gradient and the split integrating layer give the reference formulation's loss curve."""
    data = UserBatches(small_dataset, Normalizer.fit(small_dataset))
    rng = np.random.default_rng(0)
    m = make("ours", hidden=32)
    batches = [m.sample(data, small_dataset.users, rng) for _ in range(30)]
    curves = []
    for as_written in (True, False):
        m.as_written = as_written
        torch.manual_seed(0)
        net = m.build(m.cfg.widths.net_config(small_dataset.dims))
        opt = torch.optim.Adam(net.parameters(), m.cfg.outer_lr)
        curve = []
        for s, q in batches:
            loss, _ = m.meta_loss(net, s, q)
            opt.zero_grad()
            loss.backward()
            opt.step()
            curve.append(loss.item())
        curves.append(np.array(curve))
    assert curves[1][-1] < curves[1][0]  # it learns
    np.testing.assert_allclose(curves[1], curves[0], rtol=1e-4)


def test_window_dropout_gives_a_fraction_of_query_rows_their_row_alone(small_dataset):
    from models.normalization import Normalizer
    from research.sampling import UserBatches
    from research.training import without_windows

    data = UserBatches(small_dataset, Normalizer.fit(small_dataset), window=5)
    _, q = data.random_pairs(small_dataset.users[:2], 10, 2000, np.random.default_rng(0))
    dropped = without_windows(q, 5, 0.3, np.random.default_rng(1))
    w, d = q.xs.unflatten(-1, (5, -1)), dropped.xs.unflatten(-1, (5, -1))
    changed = (w != d).flatten(-2).any(-1)
    alone = (d == d[..., -1:, :]).flatten(-2).all(-1)
    assert 0.25 < changed.float().mean() < 0.35 and bool(alone[changed].all())
    assert torch.equal(d[~changed], w[~changed]) and torch.equal(dropped.target, q.target)
    assert torch.equal(without_windows(q, 5, 0.0, np.random.default_rng(1)).xs, q.xs)


def test_reptile_bias_adapts_the_bias_of_integrating_layer_2_alone():
    net, m = _net(use_embedding=False), make("reptile_bias")
    s, q = _batch(1, 9, 6).index(0), _batch(1, 9, 7).index(0)
    p = net.predictor
    bias = p.integrate2.bias.detach().clone().requires_grad_(True)
    for _ in range(m.cfg.adapt.steps):  # plain SGD on that one vector, written out
        params = {**dict(p.named_parameters()), "integrate2.bias": bias}
        (g,) = torch.autograd.grad(mse(predict_with(p, params, s), s.target).mean(), bias)
        bias = (bias - m.cfg.adapt.lr * g).detach().requires_grad_(True)
    expected = predict_with(p, {**dict(p.named_parameters()), "integrate2.bias": bias.detach()}, q)
    assert torch.allclose(m.predict_adapted(net, s, q), expected, atol=1e-12)
    assert not torch.allclose(expected, p(q.xs, q.xr, q.xh))  # the support moved it
    assert m.checkpoint_of == "reptile"  # Reptile's training, unchanged


def test_ours_from_reptile_trains_as_reptile_then_as_algorithm_1():
    m, reptile, ours = make("ours_from_reptile"), make("reptile"), make("ours")
    assert m.cfg.k_users == reptile.cfg.k_users == ours.cfg.k_users
    support, query = _batch(3, 8, 8), _batch(3, 8, 9)

    def grads(method, net, step):
        method.begin_step(step, 100)
        net.zero_grad()
        method.meta_loss(net, support, query)[0].backward()
        return {n: p.grad for n, p in net.named_parameters() if p.grad is not None}

    early, late = grads(m, _net(), 1), grads(m, _net(), 100)
    # Reptile's phase moves the predictor as Reptile moves the same weights without φ's columns.
    net = _net()
    plain = _net(use_embedding=False)
    src = dict(net.predictor.named_parameters())
    with torch.no_grad():
        for n, p in plain.predictor.named_parameters():
            p.copy_(src[n][..., : p.shape[-1]])
    for n, g in grads(reptile, plain, 1).items():
        assert torch.allclose(early[n][..., : g.shape[-1]], g, atol=1e-12), n
    assert not early["predictor.integrate2.weight"][:, CFG.hidden :].any()  # φ = 0 in that phase
    assert not any(n.startswith("init_net") for n in early)  # the initialization network waits
    for n, g in grads(ours, _net(), 100).items():  # then Algorithm 1, exactly
        assert torch.allclose(late[n], g, atol=1e-12), n
