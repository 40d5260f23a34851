"""The window never looks into the future nor across an episode boundary, and a trained
window model runs through the Python API and the folded serving predictor alike."""

import numpy as np
import torch

from models.api import Model
from models.normalization import Normalizer
from models.window import alone, segment_starts, window_index, window_rows
from research.data import Dataset
from research.sampling import UserBatches


def test_a_window_holds_only_earlier_rows_of_its_own_episode():
    user = np.repeat([0, 0, 1, 1, 1], [7, 3, 5, 1, 9])
    episode = np.repeat([0, 1, 0, 1, 2], [7, 3, 5, 1, 9])  # an episode id repeats across users
    idx = window_index(segment_starts(user, episode), 4)
    t = np.arange(len(user))[:, None]
    assert idx.shape == (len(user), 4)
    assert (idx <= t).all() and (idx[:, -1] == t[:, 0]).all()  # the current row last, nothing later
    assert (user[idx] == user[:, None]).all() and (episode[idx] == episode[:, None]).all()
    assert (np.diff(idx, axis=1) >= 0).all()  # oldest first
    starts = segment_starts(user, episode)
    assert list(np.unique(starts)) == [0, 7, 10, 15, 16]


def _user0(d):
    rows = np.flatnonzero(d.user == 0)
    return Dataset(
        **{k: getattr(d, k)[rows].copy() for k in ("state", "robot", "human", "next_human", "user", "episode")}
    )


def test_a_training_input_reads_rows_t_minus_4_to_t_of_its_own_episode(small_dataset):
    d = _user0(small_dataset)
    norm = Normalizer.fit(d)
    first_end = int(np.flatnonzero(d.episode == d.episode[0])[-1])
    t, start = first_end - 1, first_end + 1  # t inside the first episode; start: the second's first row

    def windows(data):
        return UserBatches(data, norm, window=5).data.index(np.array([t, start])).xs.reshape(2, 5, -1)

    base = windows(d)
    later = _user0(small_dataset)
    later.state[t + 1 :] += 7.0  # t's future, and the whole second episode
    w = windows(later)
    assert torch.equal(w[0], base[0]) and not torch.equal(w[1], base[1])
    earlier = _user0(small_dataset)
    earlier.state[:start] -= 3.0  # the whole first episode
    assert torch.equal(windows(earlier)[1], base[1])
    assert torch.equal(base[1], base[1][-1].expand_as(base[1]))  # an episode's first row repeats itself
    one = _user0(small_dataset)
    one.state[t - 2] += 1.0
    w = windows(one)
    assert [bool((w[0][j] != base[0][j]).any()) for j in range(5)] == [False, False, True, False, False]


def test_a_window_model_adapts_and_predicts_through_the_api(trained_window, small_dataset):
    model = Model(trained_window)
    assert model.window == 4
    d = _user0(small_dataset)
    s = slice(0, 600)
    phi, report = model.adapt(d.state[s], d.robot[s], d.human[s], d.next_human[s], episode=d.episode[s])
    assert phi.shape == (32,) and report.support_mse_after < report.support_mse_before
    q = slice(700, 760)  # consecutive rows of one episode
    assert len(np.unique(d.episode[q])) == 1
    pred = model.predict(phi, d.state[q], d.robot[q], d.human[q])
    assert np.mean((pred - d.next_human[q]) ** 2) < np.mean((d.human[q] - d.next_human[q]) ** 2)
    folded = model.folded()
    np.testing.assert_allclose(
        folded.predict(folded.bias_for(phi), d.state[q], d.robot[q], d.human[q]), pred, atol=1e-5
    )
    # A prediction reads its own row and the three before it: changing later rows changes nothing.
    state = d.state[q].copy()
    state[30:] += 1.0
    again = model.predict(phi, state, d.robot[q], d.human[q])
    np.testing.assert_array_equal(again[:30], pred[:30])
    assert not np.allclose(again[30:34], pred[30:34])


def test_alone_is_the_window_of_a_row_sent_without_recent_rows(trained_window, small_dataset):
    """What window dropout trains on (models.window.alone) is what the API reads for a row sent
    with no rows before it."""
    model = Model(trained_window)
    d = _user0(small_dataset)
    phi, _ = model.adapt(d.state[:600], d.robot[:600], d.human[:600], d.next_human[:600])
    q = slice(700, 710)
    xs, xr, xh = window_rows(model.norm.inputs(d.state[q], d.robot[q], d.human[q]), None, model.window)
    rows = torch.ones(10, dtype=torch.bool)
    with torch.no_grad():
        out = model.net.predictor(*(alone(x, model.window, rows) for x in (xs, xr, xh)), torch.as_tensor(phi)[None])
    one_by_one = [
        model.predict(phi, d.state[i : i + 1], d.robot[i : i + 1], d.human[i : i + 1]) for i in range(700, 710)
    ]
    np.testing.assert_allclose(model.norm.to_position(d.human[q], out), np.concatenate(one_by_one), atol=1e-6)
    kept = alone(xs, model.window, torch.zeros(10, dtype=torch.bool))
    assert torch.equal(kept, xs)
