"""Live quality over a real server: stream rows are scored against the position that the next row
of the same connection reports; drift; re-adaptation from the live rows; deletes clear them."""

import threading
import time

import httpx
import numpy as np
import pytest

from clients.client import Client
from models.api import Model
from tests.service.data import support_of
from tests.service.live import FAST_DRIFT, live_server
from tests.service.servers import until


def _episode(d, user, episode, n=None):
    r = np.flatnonzero((d.user == user) & (d.episode == episode))[:n]
    return d.state[r], d.robot[r], d.human[r]


def _offline(pred, human, std):
    """The paper's metric of each answer against the next row's position, computed here."""
    return float((((np.asarray(pred[:-1], np.float64) - human[1:]) / std) ** 2).mean())


@pytest.fixture(scope="module")
def server(trained, tmp_path_factory, adapt_processes):
    """One server for the module's tests (each has its own people)."""
    db = f"sqlite:///{tmp_path_factory.mktemp('quality') / 'q.db'}"
    settings = {"quality_span_s": 60, "quality_min_rows": 50, "stream_max_rate_hz": 1e6}
    settings["adapt_processes"] = adapt_processes
    with live_server(checkpoint=trained, database_url=db, **settings) as (url, keys):
        with Client(url, keys["operator"]) as c:
            yield url, keys, c


def _paced(client, user, rows, pause=0.002):
    """A stream of `rows` (state, robot, human) a little slower than the server takes them."""
    with client.stream(user) as stream:
        for i in range(len(rows[0])):
            stream.predict(rows[0][i], rows[1][i], rows[2][i])
            time.sleep(pause)


def _quality(url, keys, user):
    r = httpx.get(f"{url}/users/{user}/quality", headers={"Authorization": f"Bearer {keys['dashboard']}"})
    assert r.status_code == 200, r.text
    return r.json()


def test_live_mse_is_the_offline_mse_of_the_same_rows(server, small_dataset, trained):
    url, keys, c = server
    s = support_of(small_dataset, 5)
    c.adapt("p", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _episode(small_dataset, 5, 3, 300)
    with c.stream("p") as stream:
        answers = [stream.predict(state[i], robot[i], human[i]).next_human for i in range(len(state))]
    time.sleep(0.3)  # the connection's end scores what it held
    q = _quality(url, keys, "p")
    model = Model(trained)
    std = model.norm.std["human"]
    population = model.predict(model.zero_embedding(), state, robot, human)
    assert q["rows_scored"] == q["rows_in_span"] == len(state) - 1
    assert q["live_mse"] == pytest.approx(_offline(answers, human, std), rel=1e-4)
    assert q["live_mse_population"] == pytest.approx(_offline(population, human, std), rel=1e-3)
    assert q["support_mse"] == pytest.approx(c.user("p")["current"]["support_mse_after"])
    # A fraction of a second of live time: the person's in-control level is still being learned.
    assert q["drift"]["state"] == "warming_up" and q["drift"]["readapt_helps"]["level"] is None
    assert q["process"]["plane"] == "all"
    assert q["buffered_rows"] == len(state) - 1


def test_nothing_is_scored_across_connections(server, small_dataset):
    url, keys, c = server
    s = support_of(small_dataset, 5)
    c.adapt("two", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _episode(small_dataset, 5, 4, 200)
    for part in (slice(0, 100), slice(100, 200)):
        with c.stream("two") as stream:
            for i in range(part.start, part.stop):
                stream.predict(state[i], robot[i], human[i])
    time.sleep(0.3)
    assert _quality(url, keys, "two")["rows_scored"] == 99 + 99  # not the pair (99, 100)


@pytest.mark.full
def test_another_persons_rows_enter_drift_and_live_rows_readapt_to_them(tmp_path, small_dataset):
    """On the shipped model, which tells these people apart (the small test model hardly does)."""
    # A one-second window (the rows come faster than a robot's): it holds one person's rows.
    db = f"sqlite:///{tmp_path / 'q.db'}"
    fast = FAST_DRIFT
    with (
        live_server(database_url=db, stream_max_rate_hz=1e6, **fast) as (url, keys),
        Client(url, keys["operator"]) as c,
    ):
        _drift_and_readapt(url, keys, c, small_dataset)


def _drift_and_readapt(url, keys, c, small_dataset, other_user=2):
    s = support_of(small_dataset, 5, n=1000)
    c.adapt("d", s["state"], s["robot"], s["human"], s["next_human"])
    own, other = _episode(small_dataset, 5, 5, 400), _episode(small_dataset, other_user, 5)
    with c.stream("d") as stream:  # paced, so the person's level is learned on their own rows
        for i in range(len(own[0])):
            stream.predict(own[0][i], own[1][i], own[2][i])
            time.sleep(0.002)
    time.sleep(0.2)
    q = _quality(url, keys, "d")
    assert q["drift"]["state"] == "ok" and q["drift"]["readapt_helps"]["level"] is not None, q
    time.sleep(1.0)  # the window empties
    t0, entered = time.monotonic(), None
    with c.stream("d") as stream:  # the same id, another body
        for i in range(len(other[0])):
            stream.predict(other[0][i], other[1][i], other[2][i])
            if entered is None and i % 50 == 0 and _quality(url, keys, "d")["drift"]["state"] == "drift":
                entered = time.monotonic() - t0
    q = _quality(url, keys, "d")
    assert q["drift"]["state"] == "drift" and entered is not None, q
    # Slices of 0.05 s here: the CUSUM reaches h within a few of them of the other person's rows.
    assert entered < 2.0, entered
    assert (
        q["drift"]["readapt_helps"]["signal"]
        and q["drift"]["readapt_helps"]["cusum"] == q["drift"]["readapt_helps"]["h"]
    )
    trail = c.audit()["events"]
    assert any(e["action"] == "drift" and e["target"] == "d" and e["outcome"] == "entered" for e in trail)
    metrics = httpx.get(url + "/metrics").text
    assert 'fastadapt_drift_events_total{event="entered"}' in metrics
    # Re-adapt from the live rows (those since the drift began), then stream another trial of theirs.
    r = httpx.post(
        f"{url}/users/d/readapt", json={"source": "live"}, headers={"Authorization": f"Bearer {keys['operator']}"}
    )
    assert r.status_code == 200, r.text
    new = r.json()
    assert new["version"] == 2 and new["created_by"] == "operator" and new["n_support"] >= 50
    stale_mse = q["live_mse"]
    time.sleep(1.0)
    nxt = _episode(small_dataset, other_user, 4)
    with c.stream("d") as stream:
        for i in range(len(nxt[0])):
            stream.predict(nxt[0][i], nxt[1][i], nxt[2][i])
    time.sleep(0.3)
    after = _quality(url, keys, "d")
    # Version 2 came with episodes (live rows), so the window model answers the stream and, the
    # operator's key supplying everyone, its online state may already be version 3, which goes on
    # with version 2's live quality (service/domain/online.py).
    assert after["embedding_version"] in (2, 3) and after["live_mse"] < stale_mse
    # The rows stored as the new version's support: readapt from them (stored) works too.
    again = httpx.post(f"{url}/users/d/readapt", headers={"Authorization": f"Bearer {keys['operator']}"})
    assert again.status_code == 200 and again.json()["n_support"] == new["n_support"]


def test_a_delete_clears_the_persons_live_rows(server, small_dataset):
    url, keys, c = server
    s = support_of(small_dataset, 5)
    c.adapt("gone", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _episode(small_dataset, 5, 2, 100)
    with c.stream("gone") as stream:
        for i in range(len(state)):
            stream.predict(state[i], robot[i], human[i])
    time.sleep(0.3)
    assert _quality(url, keys, "gone")["buffered_rows"] == 99
    c.delete("gone")
    c.adapt("gone", s["state"], s["robot"], s["human"], s["next_human"])  # back, as a new version
    q = _quality(url, keys, "gone")
    assert q["buffered_rows"] == 0 and q["rows_scored"] == 0 and q["drift"]["state"] == "no_data"
    r = httpx.post(
        f"{url}/users/gone/readapt", json={"source": "live"}, headers={"Authorization": f"Bearer {keys['operator']}"}
    )
    assert r.status_code == 422 and "live rows" in r.json()["message"]


def test_quality_answers_404_for_nobody(server):
    url, keys, _ = server
    r = httpx.get(f"{url}/users/nobody/quality", headers={"Authorization": f"Bearer {keys['dashboard']}"})
    assert r.status_code == 404 and r.json()["error"] == "unknown_user"


@pytest.mark.full
def test_auto_readapt_makes_a_new_version_from_the_live_rows_on_drift(tmp_path, small_dataset):
    db = f"sqlite:///{tmp_path / 'auto.db'}"
    fast = FAST_DRIFT
    with (
        live_server(database_url=db, stream_max_rate_hz=1e6, auto_readapt=True, **fast) as (url, keys),
        Client(url, keys["operator"]) as c,
    ):
        s = support_of(small_dataset, 5, n=1000)
        c.adapt("auto", s["state"], s["robot"], s["human"], s["next_human"])
        _paced(c, "auto", _episode(small_dataset, 5, 5, 400))  # their own rows: the level is learned
        _paced(c, "auto", _episode(small_dataset, 2, 5), pause=0.001)
        until(lambda: c.user("auto")["current_version"] >= 2)
        # Version 2 is the re-adaptation; the stream that goes on may store its online state after it.
        current = next(v for v in c.versions("auto")["embeddings"] if v["version"] == 2)
        assert current["created_by"] == "live-quality" and current["n_support"] >= 50
        assert any(e["action"] == "readapt_live" and e["target"] == "auto" for e in c.audit()["events"])


def _audit_of(c, action):
    return [e for e in c.audit(limit=500)["events"] if e["action"] == action]


@pytest.mark.full
def test_a_key_that_may_not_supply_a_person_neither_enters_nor_hides_their_drift(tmp_path, small_dataset):
    """The two attacks of a robot key that may not supply `victim`, with auto re-adaptation on: it
    streams another person's recording, then wild rows, under the victim's id (which, counted, would
    put them in drift); and it runs a closed loop on the id (each row's hand the answer it just got:
    a perfect fit, which, counted, would hide a real change) while the operator streams another
    person's rows. Its rows are scored apart: no drift, no audit, no version from them, and the real
    change is found."""
    db = f"sqlite:///{tmp_path / 'attack.db'}"
    with (
        live_server(database_url=db, stream_max_rate_hz=1e6, auto_readapt=True, **FAST_DRIFT) as (url, keys),
        Client(url, keys["operator"]) as c,
        Client(url, keys["robot"]) as robot,
    ):
        s = support_of(small_dataset, 5, n=1000)
        c.adapt("victim", s["state"], s["robot"], s["human"], s["next_human"])
        _paced(c, "victim", _episode(small_dataset, 5, 5, 400))  # the victim's own rows, by the operator
        until(lambda: _quality(url, keys, "victim")["drift"]["readapt_helps"]["level"] is not None)
        other = _episode(small_dataset, 2, 5)
        order = np.random.default_rng(0).permutation(len(other[0]))[:200]
        wild = [a[order] for a in other]  # in range, but each row anywhere on the table
        sent = 0
        with robot.stream("victim") as stream:
            for rows in (other, wild):
                for i in range(len(rows[0])):
                    stream.predict(rows[0][i], rows[1][i], rows[2][i])
                    sent += 1
        # Every row the robot sent has been scored (apart) once its count is in the report.
        until(lambda: _quality(url, keys, "victim")["live_apart"].get("robot", {}).get("rows_scored", 0) == sent - 1)
        q = _quality(url, keys, "victim")
        # Not in drift. On a slow machine the victim's own rows may have left the span meanwhile
        # (warming_up: too few rows in it), which the robot's rows, scored apart, do not refill.
        assert q["drift"]["state"] in ("ok", "warming_up") and "robot" not in q["buffered_by"], q
        assert q["rows_scored"] == 399  # the victim's own rows only: the operator's stream of 400
        assert not _audit_of(c, "drift") and not _audit_of(c, "live_support") and not _audit_of(c, "readapt_live")
        assert c.user("victim")["current_version"] == 1

        # The closed loop beside a real change streamed by the operator.
        stop, answered = threading.Event(), [0]

        def closed_loop():
            own = _episode(small_dataset, 5, 4)
            with robot.stream("victim") as loop:
                hand = own[2][0]
                while not stop.is_set():
                    i = answered[0] % len(own[0])
                    hand = np.asarray(loop.predict(own[0][i], own[1][i], hand).next_human)
                    answered[0] += 1
                    time.sleep(0.001)

        looping = threading.Thread(target=closed_loop)
        looping.start()
        try:
            until(lambda: answered[0] > 100)
            time.sleep(1.0)  # the span empties of the victim's own rows
            with c.stream("victim") as stream:
                for i in range(len(other[0])):
                    stream.predict(other[0][i], other[1][i], other[2][i])
                    time.sleep(0.001)
            # Found: entered and audited (auto re-adaptation then starts the person over at once).
            until(lambda: any(e["target"] == "victim" and e["outcome"] == "entered" for e in _audit_of(c, "drift")))
        finally:
            stop.set()
            looping.join()
        made = _audit_of(c, "readapt_live")
        assert made and set(made[0]["detail"]["live_rows"]) == {"operator"}  # from the operator's rows alone


@pytest.mark.full  # a live server or a store upgrade: seconds, in the full suite
def test_rows_of_a_key_allowed_to_supply_become_the_support_and_the_audit_names_it(tmp_path, trained, small_dataset):
    from fastadapt import main

    db = f"sqlite:///{tmp_path / 'allowed.db'}"
    with (
        live_server(checkpoint=trained, database_url=db, stream_max_rate_hz=1e6, sync_interval_s=0.1) as (url, keys),
        Client(url, keys["operator"]) as c,
        Client(url, keys["robot"]) as robot,
    ):
        s = support_of(small_dataset, 5)
        c.adapt("cell1-ann", s["state"], s["robot"], s["human"], s["next_human"])
        assert main(["keys", "--database-url", db, "supplies", "robot", "cell1-*"]) == 0
        until(lambda: any(e["action"] == "key_supplies" for e in c.audit()["events"]))
        time.sleep(0.5)  # the key ring reloads on the feed's next sync
        state, robot_rows, human = _episode(small_dataset, 5, 3, 120)
        with robot.stream("cell1-ann") as stream:
            for i in range(len(state)):
                stream.predict(state[i], robot_rows[i], human[i])
        until(lambda: _quality(url, keys, "cell1-ann")["buffered_by"] == {"robot": 119})
        new = c.readapt("cell1-ann", source="live")
        assert new["version"] == 2 and new["n_support"] == 119
        made = _audit_of(c, "readapt_live")[0]
        assert made["actor"] == "operator" and made["detail"] == {"version": 2, "live_rows": {"robot": 119}}
