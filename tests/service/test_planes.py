"""A predict-plane process and a control-plane process on one store (real `fastadapt serve`
processes, SQLite and PostgreSQL): registration on one, predictions on the other, each refusing
the other's routes with where they are served."""

import json

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from tests.postgres import store_url_of
from tests.service.servers import server_processes, until

pytestmark = pytest.mark.full  # real server processes: not in make test-fast

BOUND_S = 2.0  # generous against the 0.1 s interval used here: CI machines stall
PUBLISH_S = 0.5
ROW = {"state": [0.0] * 12, "robot": [0.0, 0.0], "human": [0.0, 0.0]}


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def planes(request, trained, tmp_path_factory):
    """The two planes on one store, shared by the tests of this module (each its own people)."""
    tmp = tmp_path_factory.mktemp("planes")
    store_url = store_url_of(request, tmp)
    keys_file = tmp / "keys.json"
    # The predict plane with a worker process (it parses large batches); the control plane adapts in
    # its threads here, which saves the test a process start.
    common = {"sync_interval_s": 0.1, "quality_publish_s": PUBLISH_S, "stream_max_rate_hz": 1e6}
    with server_processes(1, store_url, trained, keys_file, plane="control", adapt_processes=0, **common) as (
        control,
        keys,
        _,
    ):
        where = {"plane_elsewhere_url": control[0], "adapt_processes": 1}
        with server_processes(1, store_url, trained, keys_file, plane="predict", **common, **where) as (predict, _, _):
            auth = {"Authorization": f"Bearer {keys['operator']}"}
            with httpx.Client(base_url=control[0], headers=auth, timeout=30) as c:
                with httpx.Client(base_url=predict[0], headers=auth, timeout=30) as p:
                    yield c, p, keys


def test_the_control_plane_registers_the_predict_plane_serves_and_each_refuses_the_other(
    planes, support, small_dataset
):
    control, predict, keys = planes
    assert control.post("/adapt", json={"user_id": "p", "support": support}).status_code == 200
    row = {"user_id": "p", **{k: support[k][0] for k in ("state", "robot", "human")}}
    assert until(lambda: predict.post("/predict", json=row).status_code == 200) < BOUND_S
    # A batch over 64 KiB is parsed by the predict plane's worker process: same answers.
    rows = np.flatnonzero(small_dataset.user == 5)[:400]
    batch = {"user_id": "p", **{k: getattr(small_dataset, k)[rows].tolist() for k in ("state", "robot", "human")}}
    assert len(json.dumps(batch)) > 64 * 1024
    big = predict.post("/predict/batch", json=batch)
    assert big.status_code == 200, big.text
    small = {"user_id": "p", **{k: v[:20] for k, v in batch.items() if k != "user_id"}}
    assert np.allclose(predict.post("/predict/batch", json=small).json()["next_human"], big.json()["next_human"][:20])
    bad = {**batch, "state": batch["state"][:-1] + [[0.0] * 11]}
    r = predict.post("/predict/batch", json=bad)  # an error raised in the worker keeps its form
    assert r.status_code == 422 and r.json()["field"] == "state" and "rectangular" in r.json()["message"]
    assert control.delete("/users/p").status_code == 204
    assert until(lambda: predict.post("/predict", json=row).status_code == 404) < BOUND_S

    # Each plane refuses the other's routes and says where they are served.
    for method, path in [("POST", "/adapt"), ("GET", "/users"), ("GET", "/users/p"), ("DELETE", "/users/p"),
                         ("POST", "/users/p/readapt"), ("GET", "/audit"), ("GET", "/dashboard"),
                         ("GET", "/dashboard/map")]:  # fmt: skip
        r = predict.request(method, path, json={"user_id": "x", "support": support} if path == "/adapt" else None)
        assert r.status_code == 421, (method, path, r.text)
        assert r.json()["error"] == "wrong_plane" and str(control.base_url) in r.json()["message"]
    r = control.post("/predict", json={"user_id": "p", **ROW})
    assert r.status_code == 421 and "predict plane" in r.json()["message"]
    assert control.post("/predict/batch", json={"user_id": "p"}).status_code == 421
    r = control.post("/v2/models/fastadapt/infer", json={})  # the protocol's routes, in its error form
    assert r.status_code == 421 and r.json()["code"] == "wrong_plane" and "predict plane" in r.json()["error"]
    with pytest.raises(Exception) as e:
        ws_url = str(control.base_url).replace("http", "ws") + "/predict/stream?user_id=p"
        connect(ws_url, additional_headers={"Authorization": f"Bearer {keys['robot']}"})
    assert "421" in str(e.value)
    for c in (control, predict):  # probes, the model and metrics on both
        assert c.get("/readyz").status_code == 200 and c.get("/model").status_code == 200
        assert c.get("/metrics").status_code == 200
    assert "/adapt" not in predict.get("/openapi.json").json()["paths"]
    assert "/predict" not in control.get("/openapi.json").json()["paths"]


def test_a_stream_on_the_predict_plane_shows_on_the_control_planes_quality_routes(planes, support, small_dataset):
    from clients.client import Client

    control, predict, keys = planes
    assert control.post("/adapt", json={"user_id": "seen", "support": support}).status_code == 200
    row = {"user_id": "seen", **{k: support[k][0] for k in ("state", "robot", "human")}}
    assert until(lambda: predict.post("/predict", json=row).status_code == 200) < BOUND_S
    rows = np.flatnonzero((small_dataset.user == 5) & (small_dataset.episode == 3))[:120]
    # An operator's key (it supplies everyone): its rows are the person's own (a robot key without a
    # grant is scored apart, tests/service/test_quality.py).
    with Client(str(predict.base_url), keys["operator"]) as robot, robot.stream("seen") as stream:
        for i in rows:
            stream.predict(small_dataset.state[i], small_dataset.robot[i], small_dataset.human[i])
    dash = {"Authorization": f"Bearer {keys['dashboard']}"}

    def scored_there() -> bool:
        q = control.get("/users/seen/quality", headers=dash).json()
        return q["rows_scored"] == len(rows) - 1 and q["process"]["plane"] == "predict"

    # The documented bound: the publish interval, the feed's sync, the connection's last batch.
    assert until(scored_there, timeout=10) < PUBLISH_S + 0.1 + BOUND_S
    q = control.get("/users/seen/quality", headers=dash).json()
    assert q["books"] == 1 and q["buffered_by"] == {"operator": len(rows) - 1}
    page = control.get("/dashboard/quality", headers=dash).json()
    assert page["total"] == 1 and [r["user_id"] for r in page["people"]] == ["seen"]
    assert page["people"][0]["process"]["plane"] == "predict"
    assert predict.get("/users/seen/quality", headers=dash).json()["process"]["plane"] == "predict"
