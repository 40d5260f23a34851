"""A kill -9 of each kind of child under load: the adapt process, the predict plane's batch parser
and a process of `serve --workers 2`. Every answer meanwhile is 200 or 503 (never 500), and the
service is whole again within the bound docs/OPERATIONS.md states."""

import json
import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from tests.service.data import support_of
from tests.service.servers import alive, server_processes, spawned_children, until

pytestmark = pytest.mark.full
BACK_WITHIN_S = 120  # a ceiling a slow, loaded 2-core machine fits in; docs/BENCHMARKS.md measures the real time


def _hammer(call, stop: threading.Event, statuses: list) -> None:
    while not stop.is_set():
        try:
            statuses.append(call().status_code)
        except httpx.HTTPError as e:
            statuses.append(type(e).__name__)


def _kill_under_load(call, victims, url):
    statuses: list = []
    stop = threading.Event()
    threads = [threading.Thread(target=_hammer, args=(call, stop, statuses)) for _ in range(2)]
    for t in threads:
        t.start()
    time.sleep(0.5)
    for pid in victims:
        os.kill(pid, signal.SIGKILL)
    until(lambda: statuses[-20:].count(200) == 20 if len(statuses) > 20 else False, timeout=BACK_WITHIN_S, every=0.1)
    stop.set()
    for t in threads:
        t.join()
    assert set(statuses) <= {200, 503}, sorted(set(map(str, statuses)))
    assert httpx.get(url + "/readyz").status_code == 200
    return statuses


def test_a_killed_adapt_process_is_replaced_and_no_write_answers_500(trained, small_dataset, tmp_path):
    db = f"sqlite:///{tmp_path / 'k.db'}"
    with server_processes(1, db, trained, tmp_path / "keys.json", adapt_processes=1, adapt_spare=True) as (
        urls,
        keys,
        procs,
    ):
        url, op = urls[0], {"Authorization": f"Bearer {keys['operator']}"}
        body = {"user_id": "u", "support": support_of(small_dataset, 0)}
        until(lambda: len(spawned_children(procs[0].pid)) == 2, timeout=60)  # the pool and its spare
        child = spawned_children(procs[0].pid)[0]

        def call():
            return httpx.post(url + "/adapt", json=body, headers=op, timeout=30)

        statuses = _kill_under_load(call, [child], url)
        assert statuses.count(200) > 20
        assert call().status_code == 200
        assert not alive(child)
        until(lambda: len(spawned_children(procs[0].pid)) == 2, timeout=60)  # a new spare


def test_the_answer_during_a_restart_says_why_and_when_to_retry(trained, small_dataset, tmp_path):
    db = f"sqlite:///{tmp_path / 'r.db'}"
    settings = {"adapt_processes": 1, "adapt_spare": "false"}  # a spare would take over before anyone saw it
    with server_processes(1, db, trained, tmp_path / "keys.json", **settings) as (urls, keys, procs):
        url, op = urls[0], {"Authorization": f"Bearer {keys['operator']}"}
        body = {"user_id": "u", "support": support_of(small_dataset, 0)}
        assert httpx.post(url + "/adapt", json=body, headers=op, timeout=30).status_code == 200
        os.kill(spawned_children(procs[0].pid)[0], signal.SIGKILL)
        seen = []
        while len(seen) < 400:
            r = httpx.post(url + "/adapt", json=body, headers=op, timeout=30)
            ready = httpx.get(url + "/readyz")
            seen.append((r.status_code, r.headers.get("retry-after"), r.json().get("error"), ready.json()))
            if r.status_code == 200:
                break
        refusals = [s for s in seen if s[0] == 503]
        assert refusals and all(s[1] == "2" and s[2] == "restarting" for s in refusals)
        assert any(s[3].get("reason") == "adapt processes restarting" for s in seen[:-1])
        assert seen[-1][0] == 200


def test_a_killed_batch_parser_of_the_predict_plane_is_replaced(trained, small_dataset, tmp_path):
    db = f"sqlite:///{tmp_path / 'p.db'}"
    with server_processes(1, db, trained, tmp_path / "keys.json") as (urls, keys, _):  # registers "u" in its threads
        op = {"Authorization": f"Bearer {keys['operator']}"}
        body = {"user_id": "u", "support": support_of(small_dataset, 0)}
        assert httpx.post(urls[0] + "/adapt", json=body, headers=op, timeout=30).status_code == 200
        spare = {"adapt_processes": 1, "adapt_spare": True}
        with server_processes(1, db, trained, tmp_path / "keys.json", plane="predict", **spare) as (
            purls,
            _,
            pprocs,
        ):
            url, robot = purls[0], {"Authorization": f"Bearer {keys['robot']}"}
            rows = support_of(small_dataset, 1, n=1500)
            batch = json.dumps({"user_id": "u", **{k: rows[k] for k in ("state", "robot", "human")}})
            assert len(batch) > 64 * 1024  # parsed by the pool
            ct = {**robot, "content-type": "application/json"}

            def call():
                return httpx.post(url + "/predict/batch", content=batch, headers=ct, timeout=30)

            until(lambda: len(spawned_children(pprocs[0].pid)) == 2, timeout=60)
            statuses = _kill_under_load(call, spawned_children(pprocs[0].pid)[:1], url)
            assert statuses.count(200) > 20
            assert np.asarray(call().json()["next_human"]).shape == (1500, 2)


def test_a_killed_server_process_of_several_is_replaced(trained, small_dataset, tmp_path):
    db = f"sqlite:///{tmp_path / 'w.db'}"
    settings = {"workers": 2, "adapt_processes": 0, "sync_interval_s": 0.1}
    with server_processes(1, db, trained, tmp_path / "keys.json", **settings) as (urls, keys, procs):
        url, op = urls[0], {"Authorization": f"Bearer {keys['operator']}"}
        body = {"user_id": "u", "support": support_of(small_dataset, 0)}
        assert httpx.post(url + "/adapt", json=body, headers=op, timeout=30).status_code == 200
        robot = {"Authorization": f"Bearer {keys['robot']}"}
        row = {"user_id": "u", **{k: support_of(small_dataset, 0, n=1)[k][0] for k in ("state", "robot", "human")}}
        before = spawned_children(procs[0].pid)
        assert len(before) == 2

        def call():
            return httpx.post(url + "/predict", json=row, headers=robot, timeout=10)

        # Both processes serve the person (the one that did not register them learns it from the feed).
        until(lambda: all(call().status_code == 200 for _ in range(20)))
        # A connection the killed process held fails as a connection error; the robot's client retries.
        statuses = [s for s in _kill_under_load_tolerant(call, before[:1]) if isinstance(s, int)]
        assert set(statuses) <= {200, 503}
        until(lambda: len(set(spawned_children(procs[0].pid)) - set(before)) == 1, timeout=BACK_WITHIN_S)
        assert all(call().status_code == 200 for _ in range(20))


def _kill_under_load_tolerant(call, victims):
    statuses: list = []
    stop = threading.Event()
    t = threading.Thread(target=_hammer, args=(call, stop, statuses))
    t.start()
    time.sleep(0.5)
    for pid in victims:
        os.kill(pid, signal.SIGKILL)
    time.sleep(3)
    stop.set()
    t.join()
    return statuses
