import numpy as np
import pytest

from models.simulated import simulate_dataset


@pytest.fixture(scope="session")
def small_dataset():
    """6 simulated users x 6 trials: enough for protocol and smoke tests, seconds to make."""
    return simulate_dataset(n_users=6, seed=11, trials=(6, 6))


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(0)
