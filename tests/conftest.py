import numpy as np
import pytest

from research.simulated import simulate_dataset


@pytest.fixture(scope="session")
def small_dataset():
    """6 simulated users x 6 trials: enough for protocol and smoke tests, seconds to make."""
    return simulate_dataset(n_users=6, seed=11, trials=(6, 6))


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def trained(small_dataset, tmp_path_factory):
    """A real (small) model of ours, meta-trained for a few seconds; returns its checkpoint stem."""
    import torch

    from research.methods import make
    from research.training import train

    torch.set_num_threads(2)
    stem = tmp_path_factory.mktemp("ckpt") / "small"
    train(
        small_dataset,
        make("ours", hidden=64),
        steps=300,
        seed=0,
        val_users=[5],
        val_every=300,
        out=stem,
        progress=False,
    )
    return stem
