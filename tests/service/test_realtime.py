"""FASTADAPT_REALTIME_PRIORITY: the serving loop's thread runs in the real-time class, every other
thread and the adapt process in the normal one, and the server answers as before."""

import os
from pathlib import Path

import httpx
import pytest

from tests.service.servers import server_processes

pytestmark = pytest.mark.full  # real server processes: not in make test-fast


def _policies(pid: int) -> dict[int, int]:
    return {int(t): os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{pid}/task")}


def _children(pid: int) -> list[int]:
    kids = []
    for t in os.listdir(f"/proc/{pid}/task"):
        kids += [int(c) for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()]
    return kids


def test_only_the_serving_loop_runs_in_the_real_time_class(store_url, trained, tmp_path, support):
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("the real-time class needs CAP_SYS_NICE")
    settings = {"realtime_priority": 5, "adapt_processes": 1}
    with server_processes(1, store_url, trained, tmp_path / "keys.json", **settings) as (urls, keys, procs):
        auth = {"Authorization": f"Bearer {keys['operator']}"}
        r = httpx.post(urls[0] + "/adapt", json={"user_id": "rt", "support": support}, headers=auth, timeout=60)
        assert r.status_code == 200
        row = {k: support[k][0] for k in ("state", "robot", "human")}
        assert httpx.post(urls[0] + "/predict", json={"user_id": "rt", **row}, headers=auth).status_code == 200
        server = procs[0].pid
        fifo = [t for t, p in _policies(server).items() if p & 0xFF == os.SCHED_FIFO]
        assert fifo == [server]  # the main thread runs the event loop; the feed and pool threads do not
        adapters = _children(server)
        assert adapters and all(p == os.SCHED_OTHER for c in adapters for p in _policies(c).values())
