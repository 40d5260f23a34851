"""Metrics, request ids, JSON logs and a clean shutdown, on real server processes."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import text

from tests.postgres import store_engine
from tests.service.live import free_port
from tests.service.servers import ROOT, server_processes, until, wait_ready


def _families(text_: str) -> dict:
    return {f.name: f for f in text_string_to_metric_families(text_)}


def _row(support, i=0):
    return {k: support[k][i] for k in ("state", "robot", "human")}


@pytest.mark.full
def test_metrics_scrape_and_json_logs_from_a_real_server(trained, tmp_path, support):
    port = free_port()
    env = {
        **os.environ,
        "FASTADAPT_DATABASE_URL": f"sqlite:///{tmp_path / 'obs.db'}",
        "FASTADAPT_CHECKPOINT": str(trained),
        "FASTADAPT_LOG_JSON": "true",
    }
    cmd = [sys.executable, "fastadapt.py", "serve", "--port", str(port), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
        keys = json.loads((tmp_path / "obs.keys.json").read_text())
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {keys['operator']}"}) as c:
            assert c.post("/adapt", json={"user_id": "m", "support": support}).status_code == 200
            r = c.post("/predict", json={"user_id": "m", **_row(support)}, headers={"X-Request-ID": "cell-7.tick-42"})
            assert r.headers["x-request-id"] == "cell-7.tick-42"
            assert len(c.post("/predict", json={"user_id": "m", **_row(support)}).headers["x-request-id"]) == 16
            assert c.post("/predict", json={"user_id": "nobody", **_row(support)}).status_code == 404
            scrape = httpx.get(url + "/metrics")  # open: the server listens on loopback
        assert scrape.status_code == 200
        f = _families(scrape.text)
        requests = {
            (s.labels["route"], s.labels["status"]): s.value
            for s in f["fastadapt_request_duration_seconds"].samples
            if s.name.endswith("_count")
        }
        assert requests[("/predict", "200")] == 2 and requests[("/predict", "404")] == 1
        assert requests[("/adapt", "200")] == 1
        adapt = {s.name: s.value for s in f["fastadapt_adapt_duration_seconds"].samples}
        assert adapt["fastadapt_adapt_duration_seconds_count"] == 1
        rows = {s.name: s.value for s in f["fastadapt_support_rows"].samples}
        assert rows["fastadapt_support_rows_sum"] == 300
        assert f["fastadapt_people_cached"].samples[0].value == 1
        ages = {s.labels["stat"]: s.value for s in f["fastadapt_embedding_age_seconds"].samples}
        assert 0 <= ages["median"] <= ages["oldest"] < 60
        info = {s.labels["role"]: s.labels for s in f["fastadapt_model_info"].samples}
        assert set(info) == {"model", "window", "horizon"}  # the shipped window and horizon models beside it
        assert info["model"]["method"] == "ours" and len(info["model"]["model_version"]) == 16
        assert info["window"]["model_version"] != info["model"]["model_version"]
        assert "fastadapt_store_errors" in f
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    tagged = [entry for entry in lines if entry["request_id"] == "cell-7.tick-42"]
    assert tagged and tagged[0]["route"] == "/predict" and tagged[0]["status"] == 200
    assert tagged[0]["user_id"] == "m" and tagged[0]["duration_ms"] > 0
    assert any(entry["route"] == "/adapt" and entry["user_id"] == "m" for entry in lines)
    for key in keys.values():
        assert key not in out
    assert str(support["state"][0][0]) not in out  # no support data


@pytest.mark.full
def test_metrics_of_all_workers_meet_in_one_scrape(trained, tmp_path, support):
    # One store: the scrape does not read it (the workers' agreeing on each store is test_replicas's).
    db = f"sqlite:///{tmp_path / 'm.db'}"
    with server_processes(1, db, trained, tmp_path / "keys.json", workers=2, sync_interval_s=0.1) as (
        urls,
        keys,
        _,
    ):
        auth = {"Authorization": f"Bearer {keys['operator']}"}
        httpx.post(urls[0] + "/adapt", json={"user_id": "w", "support": support}, headers=auth, timeout=60)
        batch = {"user_id": "w", **{k: [v] for k, v in _row(support).items()}}
        # Both workers know "w": new connections land on either (a route of its own, not counted below).
        until(
            lambda: all(httpx.post(urls[0] + "/predict/batch", json=batch, headers=auth).is_success for _ in range(10))
        )
        for _ in range(30):  # new connections land on both workers
            assert httpx.post(urls[0] + "/predict", json={"user_id": "w", **_row(support)}, headers=auth).is_success
        f = _families(httpx.get(urls[0] + "/metrics").text)
    counts = [
        s.value
        for s in f["fastadapt_request_duration_seconds"].samples
        if s.name.endswith("_count") and s.labels["route"] == "/predict"
    ]
    assert sum(counts) == 30


def test_who_may_scrape_is_a_setting(make_client):
    open_ = make_client()
    assert open_.get("/metrics", headers={"Authorization": ""}).status_code == 200
    guarded = make_client(metrics_role="dashboard")
    guarded.headers.pop("Authorization")
    assert guarded.get("/metrics").status_code == 401
    ok = guarded.get("/metrics", headers={"Authorization": f"Bearer {guarded.keys['dashboard']}"})
    assert ok.status_code == 200 and "fastadapt_request_duration_seconds" in ok.text


def test_without_metrics_answers_still_carry_a_request_id(make_client):
    c = make_client(metrics=False)
    assert c.get("/metrics").status_code == 404
    r = c.get("/users/nobody", headers={"X-Request-ID": "cell-7.tick-43"})
    assert r.status_code == 404 and r.headers["x-request-id"] == "cell-7.tick-43"
    assert len(c.get("/model").headers["x-request-id"]) == 16
    assert c.get("/model", headers={"X-Request-ID": "bad id\x7f"}).headers["x-request-id"] != "bad id\x7f"


@pytest.mark.full
def test_sigterm_in_the_middle_of_adapts_loses_nothing_acknowledged(store_url, trained, tmp_path, small_dataset):
    from tests.service.data import support_of

    servers = server_processes(1, store_url, trained, tmp_path / "keys.json", shutdown_timeout_s=10, adapt_processes=1)
    with servers as (urls, keys, procs):
        url, auth, server = urls[0], {"Authorization": f"Bearer {keys['operator']}"}, procs[0]
        acked, lock = [], threading.Lock()
        first = threading.Event()

        def adapt(i):
            body = {"user_id": f"s{i % 4}", "support": support_of(small_dataset, i % 6, n=1000)}
            try:
                r = httpx.post(url + "/adapt", json=body, headers=auth, timeout=30)
            except httpx.HTTPError:
                return
            if r.status_code == 200:
                with lock:
                    acked.append(r.json())
                first.set()

        threads = [threading.Thread(target=adapt, args=(i,)) for i in range(16)]
        for t in threads:
            t.start()
        assert first.wait(30)
        t0 = time.monotonic()
        os.kill(server.pid, signal.SIGTERM)
        for t in threads:
            t.join(40)
        server.wait(30)
        exited_after = time.monotonic() - t0
    assert exited_after < 15  # the graceful-shutdown bound, 10 s, and a margin
    assert acked
    with store_engine(store_url) as engine, engine.connect() as conn:
        stored = {
            (u, v): (json.loads(vec) if isinstance(vec, str) else vec, n, len(blob))
            for u, v, vec, n, blob in conn.execute(
                text("SELECT user_id, version, vector, n_support, support FROM embeddings")
            )
        }
        current = dict(conn.execute(text("SELECT id, current_version FROM users")).all())
    for a in acked:  # every acknowledged adapt is there, as it was answered
        vec, n, size = stored[a["user_id"], a["version"]]
        assert np.allclose(vec, a["embedding"])
    for vec, n, size in stored.values():  # and nothing is half-written
        assert len(vec) == 32 and size == n * 18 * 4
    for u, v in current.items():
        assert v == max(version for (user, version) in stored if user == u)
