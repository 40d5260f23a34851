from models.sim_report import report


def test_simulated_users_are_predictable_and_differ(small_dataset):
    r = report(small_dataset)
    # A learned predictor is far better than assuming the hand stays put ...
    assert r["zero_velocity_over_learned"] > 30
    # ... and a user's own data predicts their held-out trials better than other users' data.
    assert r["own_mse"] < r["pooled_mse"]
