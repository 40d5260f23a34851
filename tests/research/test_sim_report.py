import dataclasses

import pytest

from research.sim_report import report
from research.simulated import hidden_intent


def test_simulated_users_are_predictable_and_differ(small_dataset):
    r = report(small_dataset)
    # A learned predictor is far better than assuming the hand stays put ...
    assert r["zero_velocity_over_learned"] > 30
    # ... and a user's own data predicts their held-out trials better than other users' data.
    assert r["own_mse"] < r["pooled_mse"]


@pytest.mark.full  # seconds of simulation: not in make test-fast
def test_the_users_hidden_intent_is_what_the_inputs_miss(small_dataset):
    seen, told = report(small_dataset), report(small_dataset, extra=hidden_intent(small_dataset))
    # Given the equilibrium point no method sees, a fit on the user's own trials explains far more,
    # and each user's own body (stiffness, damping, mass) sets far more of the answer.
    assert told["own_mse"] < 0.6 * seen["own_mse"]
    assert told["own_gain_mean"] > seen["own_gain_mean"] + 0.2
    other_seed = dataclasses.replace(small_dataset, meta={**small_dataset.meta, "seed": 12})
    with pytest.raises(ValueError, match="does not reproduce"):
        hidden_intent(other_seed)
