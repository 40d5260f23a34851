"""A model with a window, served over a real server: /adapt reads the support's episodes,
/predict and /predict/batch read the recent rows, a stream keeps its connection's window, and
every path gives what the Python API gives for the same consecutive rows."""

import numpy as np
import pytest

from clients.client import Client
from clients.errors import BadInput
from models.api import Model
from tests.service.live import live_server

pytestmark = pytest.mark.full  # a live server of a window model trained for it; in process: test_window_serving.py


@pytest.fixture(scope="module")
def served(trained_window, tmp_path_factory):
    db = f"sqlite:///{tmp_path_factory.mktemp('alone_db') / 's.db'}"
    with live_server(checkpoint=trained_window, database_url=db, adapt_processes=1) as (url, keys):
        with Client(url, keys["operator"]) as c:
            yield c, Model(trained_window)


def _episode_rows(d, user):
    """A support from the end of one episode and the start of the next, and a third episode's rows
    to predict."""
    rows = np.flatnonzero(d.user == user)
    eps = np.unique(d.episode[rows])
    support = np.concatenate([rows[d.episode[rows] == eps[0]][-400:], rows[d.episode[rows] == eps[1]][:400]])
    query = rows[d.episode[rows] == eps[2]][:60]
    return support, query


def _adapt(client, model, d, user_id, user):
    s, q = _episode_rows(d, user)
    arrays = [d.state[s], d.robot[s], d.human[s], d.next_human[s]]
    stored = client.adapt(user_id, *arrays, episode=d.episode[s])
    phi, _ = model.adapt(*arrays, episode=d.episode[s])
    return stored, phi, q


def test_the_model_says_how_many_steps_it_reads(served):
    client, _ = served
    assert client.model()["window"] == 4


def test_adapt_reads_the_support_as_episodes(served, small_dataset):
    client, model = served
    stored, phi, _ = _adapt(client, model, small_dataset, "ep", 4)
    np.testing.assert_allclose(stored["embedding"], phi, rtol=1e-4, atol=1e-8)
    s, _ = _episode_rows(small_dataset, 4)
    as_one, _ = model.adapt(small_dataset.state[s], small_dataset.robot[s], small_dataset.human[s],
                            small_dataset.next_human[s])  # fmt: skip
    assert not np.array_equal(as_one, phi)  # the boundary changes two windows, so it was read
    # A re-adaptation from the stored support reads the same episodes again.
    again = client.readapt("ep")
    np.testing.assert_allclose(again["embedding"], phi, rtol=1e-4, atol=1e-8)
    with pytest.raises(ValueError, match="episode"):  # the client's binary body cannot even say it
        client.adapt("ep", small_dataset.state[s], small_dataset.robot[s], small_dataset.human[s],
                     small_dataset.next_human[s], episode=small_dataset.episode[s][:-1])  # fmt: skip
    assert client.versions("ep")["total"] == 2


def test_predict_batch_and_stream_read_the_steps_before(served, small_dataset):
    client, model = served
    d = small_dataset
    _, phi, q = _adapt(client, model, d, "pr", 5)
    want = model.predict(phi, d.state[q], d.robot[q], d.human[q])  # consecutive rows of one episode
    batch = client.predict_batch("pr", d.state[q], d.robot[q], d.human[q])
    np.testing.assert_allclose(batch.next_human, want, atol=1e-5)
    # One step with the three before it as `recent`; with none it reads as an episode's first row.
    t = 40
    recent = (d.state[q][t - 3 : t], d.robot[q][t - 3 : t], d.human[q][t - 3 : t])
    one = client.predict("pr", d.state[q][t], d.robot[q][t], d.human[q][t], recent=recent)
    np.testing.assert_allclose(one.next_human, want[t], atol=1e-5)
    alone = client.predict("pr", d.state[q][t], d.robot[q][t], d.human[q][t])
    first = model.predict(phi, d.state[q][t : t + 1], d.robot[q][t : t + 1], d.human[q][t : t + 1])[0]
    np.testing.assert_allclose(alone.next_human, first, atol=1e-5)
    # More recent rows than the window: only the last three count.
    longer = (d.state[q][:t], d.robot[q][:t], d.human[q][:t])
    np.testing.assert_allclose(client.predict("pr", d.state[q][t], d.robot[q][t], d.human[q][t],
                               recent=longer).next_human, want[t], atol=1e-5)  # fmt: skip
    # A batch continues from `recent` as well.
    tail = slice(t, len(q))
    cont = client.predict_batch("pr", d.state[q][tail], d.robot[q][tail], d.human[q][tail], recent=recent)
    np.testing.assert_allclose(cont.next_human, want[tail], atol=1e-5)
    for binary in (True, False):
        with client.stream("pr", binary=binary) as stream:
            got = [stream.predict(d.state[i], d.robot[i], d.human[i]).next_human for i in q]
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_recent_rows_are_checked_like_the_others(served, small_dataset):
    client, model = served
    d = small_dataset
    _, _, q = _adapt(client, model, d, "bad", 5)
    bad = (d.state[q][:3, :-1], d.robot[q][:3], d.human[q][:3])
    with pytest.raises(BadInput) as e:
        client.predict("bad", d.state[q][3], d.robot[q][3], d.human[q][3], recent=bad)
    assert e.value.field == "recent.state"
    nan = d.human[q][:3].copy()
    nan[1, 0] = 1e30
    with pytest.raises(BadInput) as e:
        client.predict_batch("bad", d.state[q][3:5], d.robot[q][3:5], d.human[q][3:5],
                             recent=(d.state[q][:3], d.robot[q][:3], nan))  # fmt: skip
    assert e.value.field == "recent.human"
