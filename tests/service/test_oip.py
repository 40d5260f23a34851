"""The Open Inference Protocol over a real server, through the real `tritonclient.http` client (JSON
and binary tensors) and raw HTTP: its answers equal /predict's, /predict/batch's and
/predict/horizon's for the same rows, and its errors are the protocol's, with a 4xx."""

import json

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from clients.client import Client, Plan
from tests.service.live import live_server

pytestmark = pytest.mark.full  # a live server with three checkpoints

T = 12


@pytest.fixture(scope="module")
def served(trained, calibrated_window, trained_horizon, planned_dataset, tmp_path_factory):
    db = f"sqlite:///{tmp_path_factory.mktemp('oip_db') / 's.db'}"
    settings = dict(
        checkpoint=trained,
        window_checkpoint=str(calibrated_window),
        horizon_checkpoint=str(trained_horizon),
        database_url=db,
        max_horizon=30,
        forecast_processes=1,  # the default: the rollouts in a process of their own
        max_plans=4,
    )
    with live_server(**settings) as (url, keys), Client(url, keys["operator"]) as operator:
        d = planned_dataset
        rows = np.flatnonzero((d.user == 1) & (d.episode < 2))
        operator.adapt("p1", d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows], episode=d.episode[rows])
        rows = np.flatnonzero((d.user == 2) & (d.episode < 2))
        operator.adapt("p2", d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows], episode=d.episode[rows])
        triton_client = triton.InferenceServerClient(url.removeprefix("http://"))
        yield url, keys, operator, triton_client
        triton_client.close()


def _auth(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def _inputs(arrays: dict, binary: bool) -> list:
    out = []
    for name, a in arrays.items():
        a = np.ascontiguousarray(a, np.float32)
        t = triton.InferInput(name, list(a.shape), "FP32")
        t.set_data_from_numpy(a, binary_data=binary)
        out.append(t)
    return out


def _rows(d, idx):
    return {"state": d.state[idx], "robot": d.robot[idx], "human": d.human[idx]}


def test_health_and_metadata_speak_the_protocol(served):
    url, keys, _, tc = served
    assert tc.is_server_live() and tc.is_server_ready()
    assert "binary_tensor_data" in tc.get_server_metadata()["extensions"]
    robot = _auth(keys["robot"])
    assert tc.is_model_ready("fastadapt", headers=robot) and tc.is_model_ready("fastadapt-forecast", headers=robot)
    meta = tc.get_model_metadata("fastadapt", headers=robot)
    shapes = {t["name"]: (t["datatype"], t["shape"]) for t in meta["inputs"]}
    assert shapes["state"] == ("FP32", [-1, 12]) and shapes["human"] == ("FP32", [-1, 2])
    assert "recent_state" in shapes and meta["outputs"][0]["name"] == "next_human"
    version = meta["versions"][0]
    assert tc.get_model_metadata("fastadapt", version, headers=robot)["name"] == "fastadapt"
    forecast = tc.get_model_metadata("fastadapt-forecast", headers=robot)
    assert {t["name"] for t in forecast["outputs"]} == {"positions", "velocities", "region_radius"}


@pytest.mark.parametrize("binary", [True, False])
def test_infer_equals_predict_and_predict_batch(served, planned_dataset, binary):
    url, keys, operator, tc = served
    d = planned_dataset
    q = np.flatnonzero((d.user == 1) & (d.episode == 3))[:30]
    robot = _auth(keys["robot"])
    outputs = [triton.InferRequestedOutput("next_human", binary_data=binary)]
    got = tc.infer(
        "fastadapt", _inputs(_rows(d, q), binary), outputs=outputs, parameters={"user_id": "p1"}, headers=robot
    )
    batch = operator.predict_batch("p1", d.state[q], d.robot[q], d.human[q])
    np.testing.assert_allclose(got.as_numpy("next_human"), batch.next_human, rtol=1e-6, atol=1e-6)
    first = operator.predict("p1", d.state[q[0]], d.robot[q[0]], d.human[q[0]])
    np.testing.assert_allclose(got.as_numpy("next_human")[0], first.next_human, rtol=1e-6, atol=1e-6)
    response = got.get_response()
    assert response["model_version"] == batch.model_version
    assert response["parameters"]["embedding_version"] == batch.embedding_version
    # With the rows before them (`recent`), the window model answers, as on /predict/batch.
    before = np.flatnonzero((d.user == 1) & (d.episode == 3))[30:35]
    arrays = {**_rows(d, before[-1:]), **{f"recent_{k}": v for k, v in _rows(d, before[:-1]).items()}}
    windowed = tc.infer("fastadapt", _inputs(arrays, binary), parameters={"user_id": "p1"}, headers=robot)
    recent = (d.state[before[:-1]], d.robot[before[:-1]], d.human[before[:-1]])
    want = operator.predict_batch("p1", *(a[before[-1:]] for a in (d.state, d.robot, d.human)), recent=recent)
    np.testing.assert_allclose(windowed.as_numpy("next_human"), want.next_human, rtol=1e-6, atol=1e-6)
    response = windowed.get_response()
    assert response["model_version"] == want.model_version != batch.model_version
    assert response["parameters"]["region_level"] == pytest.approx(want.region.level)
    assert response["parameters"]["region_radius"] == pytest.approx(want.region.radius)


def test_the_forecast_model_equals_predict_horizon(served, planned_dataset):
    url, keys, operator, tc = served
    d = planned_dataset
    start = np.flatnonzero((d.user == 1) & (d.episode == 3) & (d.plan_step == 0))[0]
    before = np.arange(start - 5, start)
    plans = [Plan(d.reference[start : start + T] + dx, *d.guide_gains[start]) for dx in (0.0, 0.02)]
    arrays = {
        **_rows(d, [start]),
        **{f"recent_{k}": v for k, v in _rows(d, before).items()},
        "reference": np.stack([p.reference for p in plans]),
        "gains": np.array([[p.stiffness, p.damping, p.force_limit] for p in plans]),
    }
    got = tc.infer(
        "fastadapt-forecast", _inputs(arrays, True), parameters={"user_id": "p1"}, headers=_auth(keys["robot"])
    )
    recent = (d.state[before], d.robot[before], d.human[before])
    want = operator.predict_horizon("p1", d.state[start], d.robot[start], d.human[start], plans=plans, recent=recent)
    np.testing.assert_allclose(got.as_numpy("positions"), want.positions, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.as_numpy("velocities"), want.velocities, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.as_numpy("region_radius"), want.region["radius"], rtol=1e-6)
    assert got.get_response()["parameters"]["region_level"] == want.region["level"]
    assert got.get_response()["model_version"] == want.model_version


def _refused(tc, keys, model="fastadapt", arrays=None, user="p1", key="robot", datatype="FP32") -> tuple[int, str]:
    arrays = arrays or {"state": np.zeros((1, 12)), "robot": np.zeros((1, 2)), "human": np.zeros((1, 2))}
    inputs = []
    for name, a in arrays.items():
        t = triton.InferInput(name, list(a.shape), datatype)
        t.set_data_from_numpy(np.ascontiguousarray(a, triton_dtype(datatype)))
        inputs.append(t)
    headers = _auth(keys[key]) if key else None
    with pytest.raises(InferenceServerException) as e:
        tc.infer(model, inputs, parameters={"user_id": user}, headers=headers)
    return int(e.value.status()), e.value.message()


def triton_dtype(datatype: str):
    from tritonclient.utils import triton_to_np_dtype

    return triton_to_np_dtype(datatype)


def test_bad_requests_get_the_protocols_error_with_a_4xx(served):
    url, keys, _, tc = served
    zeros = {"state": np.zeros((2, 12)), "robot": np.zeros((2, 2)), "human": np.zeros((3, 2))}
    status, message = _refused(tc, keys, arrays=zeros)
    assert status == 422 and "human" in message
    assert (
        _refused(tc, keys, arrays={"state": np.zeros((1, 11)), "robot": np.zeros((1, 2)), "human": np.zeros((1, 2))})[0]
        == 422
    )
    status, message = _refused(tc, keys, datatype="INT32")
    assert status == 422 and "FP32" in message
    assert _refused(tc, keys, model="nobody")[0] == 404
    status, message = _refused(tc, keys, user="stranger")
    assert status == 404 and "stranger" in message
    assert _refused(tc, keys, key=None)[0] == 401
    assert _refused(tc, keys, key="dashboard")[0] == 403
    far = {"state": np.full((1, 12), 1e12), "robot": np.zeros((1, 2)), "human": np.zeros((1, 2))}
    assert _refused(tc, keys, arrays=far)[0] == 422


def test_raw_bodies_nested_data_binary_answers_and_the_error_shape(served, planned_dataset):
    url, keys, operator, _ = served
    d = planned_dataset
    q = np.flatnonzero(d.user == 2)[:3]
    robot = _auth(keys["robot"])
    nested = {
        "id": "r-1",
        "parameters": {"user_id": "p2", "binary_data_output": True},
        "inputs": [
            {"name": g, "shape": list(a.shape), "datatype": "FP64", "data": a.tolist()} for g, a in _rows(d, q).items()
        ],
    }
    r = httpx.post(f"{url}/v2/models/fastadapt/infer", json=nested, headers=robot)
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    n = int(r.headers["inference-header-content-length"])
    head = json.loads(r.content[:n])
    assert head["id"] == "r-1" and head["outputs"][0]["parameters"]["binary_data_size"] == 3 * 2 * 4
    got = np.frombuffer(r.content[n:], "<f4").reshape(3, 2)
    want = operator.predict_batch("p2", d.state[q], d.robot[q], d.human[q]).next_human
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    # Refusals, each in the protocol's shape: {"error": message, "code": ...}.
    twice = {**nested, "inputs": nested["inputs"] + nested["inputs"][:1]}
    short = {**nested, "inputs": [{**nested["inputs"][0], "parameters": {"binary_data_size": 10}, "data": None}]}
    for body, headers, status in [
        (twice, {}, 422),
        (short, {}, 422),
        ({**nested, "parameters": {"user_id": "p2\n"}}, {}, 422),
        (nested, {"Inference-Header-Content-Length": "999999"}, 422),
        (nested, {"Content-Type": "text/plain"}, 415),
    ]:
        raw = json.dumps(body).encode()
        r = httpx.post(f"{url}/v2/models/fastadapt/infer", content=raw, headers={**robot, **headers})
        assert r.status_code == status, r.text
        assert isinstance(r.json()["error"], str) and r.json()["code"]
    r = httpx.get(f"{url}/v2/models/fastadapt/versions/0000/ready", headers=robot)
    assert r.status_code == 404 and "0000" in r.json()["error"]
    r = httpx.get(f"{url}/v2/nothing", headers=robot)
    assert r.status_code == 404 and r.json()["code"] == "not_found"
