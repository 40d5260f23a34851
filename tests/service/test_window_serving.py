"""Two models in one server: a one-step model and, beside it, a model that reads a window.
A person registered with episodes gets an embedding of each in one version; the window model
answers the clients that feed it a window (a stream, `recent`), the one-step model every other
call and every person registered without episodes. Over real servers: an adapt process, and a
second server on the same store that learns the version through the change feed."""

import time

import httpx
import numpy as np
import pytest

from clients.client import Client
from clients.errors import UnknownUser
from models.api import Model
from tests.service.live import live_server


@pytest.fixture(scope="module", params=["trained_window", "trained_reptile_bias"])
def served(request, trained, tmp_path_factory):
    """Beside the one-step model, a window model of ours (φ) and one of Reptile's (a person's bias)."""
    window_stem = request.getfixturevalue(request.param)
    db = f"sqlite:///{tmp_path_factory.mktemp('window_db') / 's.db'}"
    settings = dict(checkpoint=trained, window_checkpoint=str(window_stem), database_url=db)
    with live_server(adapt_processes=1, **settings) as (url, keys):
        with Client(url, keys["operator"]) as c:
            yield c, Model(trained), Model(window_stem), settings


def _rows(d, user):
    """A support from the end of one episode and the start of the next, and a third episode's rows."""
    rows = np.flatnonzero(d.user == user)
    eps = np.unique(d.episode[rows])
    support = np.concatenate([rows[d.episode[rows] == eps[0]][-300:], rows[d.episode[rows] == eps[1]][:300]])
    return support, rows[d.episode[rows] == eps[2]][:40]


def _register(client, d, user_id, user, episodes=True):
    s, q = _rows(d, user)
    arrays = [d.state[s], d.robot[s], d.human[s], d.next_human[s]]
    return client.adapt(user_id, *arrays, episode=d.episode[s] if episodes else None), arrays, d.episode[s], q


@pytest.mark.full  # real server processes (an adapt process)
def test_the_model_names_the_window_model_beside_it(served):
    client, one_step, window, _ = served
    info = client.model()
    assert (info["model_version"], info["window"]) == (one_step.version, 1)
    assert info["window_model"]["model_version"] == window.version
    assert info["window_model"]["window"] == 4


@pytest.mark.full  # real server processes (an adapt process)
def test_a_person_registered_with_episodes_gets_both_embeddings(served, small_dataset):
    client, one_step, window, _ = served
    stored, arrays, episode, _ = _register(client, small_dataset, "both", 4)
    phi, report = one_step.adapt(*arrays)
    w_phi, w_report = window.adapt(*arrays, episode=episode)
    np.testing.assert_allclose(stored["embedding"], phi, rtol=1e-4, atol=1e-8)
    assert stored["model_version"] == one_step.version
    w = stored["window"]
    assert w["model_version"] == window.version
    np.testing.assert_allclose(w["embedding"], w_phi, rtol=1e-4, atol=1e-8)
    assert w["support_mse_after"] == pytest.approx(w_report.support_mse_after, rel=1e-4)
    # Re-adapted from the stored support, with its episodes: both again, the same numbers.
    again = client.readapt("both")
    assert again["version"] == stored["version"] + 1
    np.testing.assert_allclose(again["window"]["embedding"], w_phi, rtol=1e-4, atol=1e-8)
    assert client.versions("both")["embeddings"][-1]["window"] == again["window"]


@pytest.mark.full  # real server processes (an adapt process)
def test_the_window_model_answers_where_the_client_feeds_a_window(served, small_dataset):
    client, one_step, window, _ = served
    d = small_dataset
    stored, arrays, episode, q = _register(client, d, "fed", 5)
    phi, w_phi = np.asarray(stored["embedding"]), np.asarray(stored["window"]["embedding"])
    want = window.predict(w_phi, d.state[q], d.robot[q], d.human[q])  # consecutive rows of one episode
    bare = one_step.predict(phi, d.state[q], d.robot[q], d.human[q])
    t = 20
    recent = (d.state[q][:t], d.robot[q][:t], d.human[q][:t])
    fed = client.predict("fed", d.state[q][t], d.robot[q][t], d.human[q][t], recent=recent)
    np.testing.assert_allclose(fed.next_human, want[t], atol=1e-5)
    assert (fed.model_version, fed.embedding_version) == (window.version, stored["version"])
    # The current row alone: the one-step model, whose answer needs no window.
    alone = client.predict("fed", d.state[q][t], d.robot[q][t], d.human[q][t])
    np.testing.assert_allclose(alone.next_human, bare[t], atol=1e-5)
    assert alone.model_version == one_step.version
    # A batch: with `recent` (empty at an episode's start) the window model, without it the one-step one.
    start = tuple(a[:0] for a in recent)
    batch = client.predict_batch("fed", d.state[q], d.robot[q], d.human[q], recent=start)
    np.testing.assert_allclose(batch.next_human, want, atol=1e-5)
    assert batch.model_version == window.version
    plain = client.predict_batch("fed", d.state[q], d.robot[q], d.human[q])
    np.testing.assert_allclose(plain.next_human, bare, atol=1e-5)
    for binary in (True, False):
        with client.stream("fed", binary=binary) as stream:
            answers = [stream.predict(d.state[i], d.robot[i], d.human[i]) for i in q]
        np.testing.assert_allclose([a.next_human for a in answers], want, atol=1e-5)
        assert {a.model_version for a in answers} == {window.version}


@pytest.mark.full  # real server processes (an adapt process)
def test_without_episodes_the_one_step_model_answers_every_call(served, small_dataset):
    client, one_step, _, _ = served
    d = small_dataset
    stored, _, _, q = _register(client, d, "plain", 3, episodes=False)
    assert stored["window"] is None  # its rows are not known to be steps in time order
    bare = one_step.predict(np.asarray(stored["embedding"]), d.state[q], d.robot[q], d.human[q])
    recent = (d.state[q][:5], d.robot[q][:5], d.human[q][:5])
    fed = client.predict("plain", d.state[q][5], d.robot[q][5], d.human[q][5], recent=recent)
    np.testing.assert_allclose(fed.next_human, bare[5], atol=1e-5)
    assert fed.model_version == one_step.version
    with client.stream("plain") as stream:
        got = [stream.predict(d.state[i], d.robot[i], d.human[i]).next_human for i in q]
    np.testing.assert_allclose(got, bare, atol=1e-5)


@pytest.mark.full  # real server processes (an adapt process)
def test_live_quality_holds_a_window_stream_to_the_window_embedding(served, small_dataset):
    client, _, _, _ = served
    d = small_dataset
    stored, _, _, q = _register(client, d, "scored", 2)
    with client.stream("scored") as stream:
        for i in q:
            stream.predict(d.state[i], d.robot[i], d.human[i])
    auth = {"Authorization": f"Bearer {client.key}"}
    report = httpx.get(f"{client.base_url}/users/scored/quality", headers=auth).json()
    assert report["support_mse"] == pytest.approx(stored["window"]["support_mse_after"])
    assert report["rows_scored"] == len(q) - 1  # each row is scored once the next one has arrived


@pytest.mark.full  # real server processes (an adapt process)
def test_another_server_on_the_store_learns_both_through_the_change_feed(served, small_dataset):
    client, _, window, settings = served
    d = small_dataset
    with live_server(adapt_processes=0, **settings) as (url, keys):
        with Client(url, keys["operator"]) as replica:
            stored, _, _, q = _register(client, d, "elsewhere", 1)
            recent = (d.state[q][:5], d.robot[q][:5], d.human[q][:5])
            for _ in range(200):  # the feed polls every FASTADAPT_SYNC_INTERVAL_S
                try:
                    got = replica.predict("elsewhere", d.state[q][5], d.robot[q][5], d.human[q][5], recent=recent)
                    break
                except UnknownUser:
                    time.sleep(0.02)
            assert (got.model_version, got.embedding_version) == (window.version, stored["version"])
            want = client.predict("elsewhere", d.state[q][5], d.robot[q][5], d.human[q][5], recent=recent)
            assert got.next_human == want.next_human


def test_in_process_recent_is_answered_by_the_window_model(make_client, small_dataset, trained_window):
    """The fast loop's check of the routing (the live servers above are in the full suite)."""
    d, window = small_dataset, Model(trained_window)
    client = make_client(window_checkpoint=str(trained_window))
    s, q = _rows(d, 4)
    support = {k: getattr(d, k)[s].tolist() for k in ("state", "robot", "human", "next_human")}
    stored = client.post("/adapt", json={"user_id": "p", "support": support | {"episode": d.episode[s].tolist()}})
    w_phi = np.asarray(stored.json()["window"]["embedding"])
    want = window.predict(w_phi, d.state[q], d.robot[q], d.human[q])
    row = {k: getattr(d, k)[q[9]].tolist() for k in ("state", "robot", "human")}
    recent = {k: getattr(d, k)[q[:9]].tolist() for k in ("state", "robot", "human")}
    got = client.post("/predict", json={"user_id": "p", **row, "recent": recent}).json()
    assert got["model_version"] == window.version
    np.testing.assert_allclose(got["next_human"], want[9], atol=1e-5)
    assert client.post("/predict", json={"user_id": "p", **row}).json()["model_version"] != window.version


def test_by_default_the_shipped_window_model_stands_beside_a_one_step_checkpoint(make_client, trained_window):
    from models.files import SHIPPED_WINDOW

    assert make_client().get("/model").json()["window_model"]["model_version"] == Model(SHIPPED_WINDOW).version
    assert make_client(window_checkpoint="none").get("/model").json()["window_model"] is None
    assert make_client(checkpoint=trained_window).get("/model").json()["window_model"] is None  # it reads one


def test_readapt_gives_the_people_registered_with_episodes_a_new_window_model(
    make_client, store_url, small_dataset, trained, trained_window, monkeypatch, capsys
):
    from fastadapt import main

    d = small_dataset
    one = make_client(window_checkpoint="none")
    for user_id, user, episodes in (("eps", 4, True), ("rows", 3, False)):
        s, _ = _rows(d, user)
        support = {k: getattr(d, k)[s].tolist() for k in ("state", "robot", "human", "next_human")}
        if episodes:
            support["episode"] = d.episode[s].tolist()
        assert one.post("/adapt", json={"user_id": user_id, "support": support}).json()["window"] is None
    monkeypatch.setenv("FASTADAPT_WINDOW_CHECKPOINT", str(trained_window))
    readapt = ["readapt", "--checkpoint", str(trained), "--database-url", store_url]
    assert main(readapt) == 0
    assert "re-adapted 1 people" in capsys.readouterr().out
    both = make_client(window_checkpoint=str(trained_window))
    assert both.get("/users/eps").json()["current"]["window"]["model_version"] == Model(trained_window).version
    assert both.get("/users/rows").json()["current"]["version"] == 1  # no episodes: nothing for a window to read
    assert main(readapt) == 0 and "re-adapted 0 people" in capsys.readouterr().out
