"""Eq. 2 term by term against formulas written out here, the ablation switches, and the supervised
baselines, on a tiny float64 network."""

import copy

import numpy as np
import pytest
import torch

from models.networks import NetConfig
from models.normalization import Batch, Normalizer
from research.methods import make
from research.methods.ours import embed_as_written, head_as_written
from research.sampling import UserBatches

CFG = NetConfig(3, 2, 2, embedding_dim=4, state_width=5, robot_width=3, human_width=3, hidden=6, encoder_hidden=6)


def _batch(k, b, seed):
    g = torch.Generator().manual_seed(seed)
    t = lambda d: torch.randn(k, b, d, generator=g, dtype=torch.float64)  # noqa: E731
    return Batch(t(3), t(2), t(2), t(2), t(2))


def _built(name, **overrides):
    method = make(name, **overrides)
    torch.manual_seed(0)
    return method, method.build(CFG).double()


def _eq2(net, method, support, query, lambda_init, lambda_bias) -> torch.Tensor:
    """Eq. 2 from its definition: the mean over users of the query MSE with the adapted φ′,
    + λ1 · mean over users of ‖stopgrad(φ′) − φ‖², + λ2 · ‖mean over users of φ′‖²."""
    phi0, phi = embed_as_written(net, support, method.cfg.train_adapt)
    p = net.predictor
    per_user = []
    for k in range(query.xs.shape[0]):
        pred = head_as_written(p, p.trunk(query.xs[k], query.xr[k], query.xh[k]), phi[k])
        per_user.append(((pred - query.target[k]) ** 2).mean())
    loss = torch.stack(per_user).mean()
    init_term = torch.stack([((phi[k].detach() - phi0[k]) ** 2).sum() for k in range(len(per_user))]).mean()
    bias_term = (torch.stack([phi[k] for k in range(len(per_user))]).mean(0) ** 2).sum()
    return loss + lambda_init * init_term + lambda_bias * bias_term


@pytest.mark.parametrize("lambda_init, lambda_bias", [(0.0, 0.0), (0.7, 0.0), (0.0, 1.3), (0.7, 1.3)])
def test_the_meta_loss_is_eq2_term_by_term(lambda_init, lambda_bias):
    method, net = _built("ours", lambda_init=lambda_init, lambda_bias=lambda_bias)
    support, query = _batch(5, 7, 1), _batch(5, 7, 2)
    loss, _ = method.meta_loss(net, support, query)
    assert torch.allclose(loss, _eq2(net, method, support, query, lambda_init, lambda_bias), atol=1e-12)


def test_the_init_term_trains_the_initialization_and_not_the_head():
    """stopgrad(φ′): λ1's term moves the networks before φ (which the initialization network
    reads) but no weight after the concatenation; λ2's term reaches the head through φ′."""
    support, query = _batch(5, 7, 1), _batch(5, 7, 2)
    grads = {}
    for name, lambdas in {"none": (0.0, 0.0), "init": (1.0, 0.0), "bias": (0.0, 1.0)}.items():
        method, net = _built("ours", lambda_init=lambdas[0], lambda_bias=lambdas[1])
        method.meta_loss(net, support, query)[0].backward()
        grads[name] = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    head = [n for n in grads["none"] if n.startswith(("predictor.out.", "predictor.integrate2."))]
    encoder = [n for n in grads["none"] if n.startswith("init_net.")]
    assert head and encoder
    for n in head:
        assert torch.allclose(grads["init"][n], grads["none"][n], atol=1e-12), n
    assert any(not torch.allclose(grads["init"][n], grads["none"][n]) for n in encoder)
    assert any(not torch.allclose(grads["bias"][n], grads["none"][n]) for n in head)


def test_without_ue_initialization_phi_starts_at_zero_and_there_is_no_init_term():
    method, net = _built("ours_no_ue_init")
    assert net.init_net is None and method.cfg.k_users == 5 and method.cfg.n_support == 200
    support, query = _batch(5, 7, 1), _batch(5, 7, 2)
    phi0, _ = embed_as_written(net, support, method.cfg.train_adapt)
    assert torch.count_nonzero(phi0) == 0
    loss, _ = method.meta_loss(net, support, query)
    expected = _eq2(net, method, support, query, lambda_init=0.0, lambda_bias=method.cfg.lambda_bias)
    assert torch.allclose(loss, expected, atol=1e-12)


def test_without_bias_reduction_one_user_a_meta_update_and_no_bias_term():
    method, net = _built("ours_no_bias_reduction")
    ours = make("ours")
    assert (method.cfg.k_users, method.cfg.n_support) == (1, 1000) and (ours.cfg.k_users, ours.cfg.n_support) == (
        5,
        200,
    )
    assert net.init_net is not None
    support, query = _batch(1, 9, 1), _batch(1, 9, 2)
    loss, _ = method.meta_loss(net, support, query)
    expected = _eq2(net, method, support, query, lambda_init=method.cfg.lambda_init, lambda_bias=0.0)
    assert torch.allclose(loss, expected, atol=1e-12)
    assert method.cfg.lambda_bias > 0  # the setting is there; the switch is what drops the term


def test_supervised_fixed_ignores_the_support_and_fine_tuning_takes_five_sgd_steps_on_it():
    fixed, net = _built("supervised_fixed")
    tuned = make("supervised_finetuned")
    assert net.init_net is None and tuned.cfg.adapt.steps == 5 and tuned.cfg.adapt.lr == 0.01
    query, a, b = _batch(1, 6, 1).index(0), _batch(1, 8, 2).index(0), _batch(1, 8, 3).index(0)
    assert torch.equal(fixed.predict_adapted(net, a, query), fixed.predict_adapted(net, b, query))
    # Fine-tuning written out: plain SGD at 0.01 on the support's mean squared error, 5 times.
    copy_of = copy.deepcopy(net.predictor)
    opt = torch.optim.SGD(copy_of.parameters(), lr=0.01)
    for _ in range(5):
        opt.zero_grad()
        ((copy_of(a.xs, a.xr, a.xh) - a.target) ** 2).mean().backward()
        opt.step()
    with torch.no_grad():
        expected = copy_of(query.xs, query.xr, query.xh)
    got = tuned.predict_adapted(net, a, query)
    assert torch.allclose(got, expected, atol=1e-12)
    assert not torch.allclose(got, fixed.predict_adapted(net, a, query))


def test_supervised_training_draws_pooled_rows_and_fits_them(small_dataset):
    fixed = make("supervised_fixed", n_query=64)
    torch.manual_seed(0)
    net = fixed.build(NetConfig(12, 2, 2, hidden=16))
    data = UserBatches(small_dataset, Normalizer.fit(small_dataset))
    support, query = fixed.sample(data, np.array([0, 1, 2]), np.random.default_rng(0))
    assert support is query and query.xs.shape[0] == 64
    rows = {tuple(r) for r in data.data.xs[np.concatenate([data.rows[u] for u in (0, 1, 2)])].tolist()}
    assert {tuple(r) for r in query.xs.tolist()} <= rows  # drawn from the training users' rows only
    loss, _ = fixed.meta_loss(net, support, query)
    pred = net.predictor(query.xs, query.xr, query.xh)
    assert torch.isclose(loss, ((pred - query.target) ** 2).mean())
