"""POST /predict/horizon and the stream's forecast messages over a real server: a one-step model,
the window model beside it and a plan forecaster reading the window model's vectors, through the
client library (sync and async) and raw HTTP for the limits."""

import asyncio
import json
import shutil

import httpx
import numpy as np
import pytest

from clients.client import AsyncClient, Client, Plan
from clients.errors import BadInput, BodyTooLarge, Forbidden, NoForecasts, UnknownUser
from models import planned
from models.api import Model
from models.horizon import window_of
from tests.service.live import live_server

pytestmark = pytest.mark.full  # a live server and three checkpoints: in the full suite

T, MAX_PLANS = 20, 4


@pytest.fixture(scope="module")
def served(trained, trained_reptile_bias, trained_horizon, tmp_path_factory):
    db = f"sqlite:///{tmp_path_factory.mktemp('horizon_db') / 's.db'}"
    settings = dict(
        checkpoint=trained,
        window_checkpoint=str(trained_reptile_bias),
        horizon_checkpoint=str(trained_horizon),
        database_url=db,
        max_horizon=30,
        forecast_processes=1,  # the default: the rollouts in a process of their own
        max_plans=MAX_PLANS,
        max_horizon_body_bytes=64 * 1024,
    )
    with live_server(**settings) as (url, keys):
        with Client(url, keys["operator"]) as c:
            yield c, url, keys


@pytest.fixture(scope="module")
def person(served, planned_dataset):
    """A person registered with episodes (so the window model, and the horizon model, serve them)
    and a planned segment of another of their episodes."""
    client, _, _ = served
    d = planned_dataset
    rows = np.flatnonzero((d.user == 1) & (d.episode < 2))
    arrays = [d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows]]
    stored = client.adapt("h1", *arrays, episode=d.episode[rows])
    start = np.flatnonzero((d.user == 1) & (d.episode == 3) & (d.plan_step == 0))[0]
    before = slice(start - 5, start)
    recent = (d.state[before], d.robot[before], d.human[before])
    plan = Plan(d.reference[start : start + T], *d.guide_gains[start])
    return stored, (d.state[start], d.robot[start], d.human[start]), recent, plan


def _moved(plan: Plan, dx: float) -> Plan:
    return Plan(np.asarray(plan.reference) + dx, plan.stiffness, plan.damping, plan.force_limit)


def test_k_plans_give_k_trajectories_of_length_t(served, person, trained_horizon):
    client, _, _ = served
    stored, now, recent, plan = person
    one = client.predict_horizon("h1", *now, plan=plan, recent=recent)
    many = client.predict_horizon("h1", *now, plans=[plan, _moved(plan, 0.005), _moved(plan, -0.005)], recent=recent)
    assert np.shape(one.positions) == np.shape(one.velocities) == (T, 2)
    assert np.shape(many.positions) == np.shape(many.velocities) == (3, T, 2)
    np.testing.assert_allclose(many.positions[0], one.positions, atol=1e-6)
    # The plan forecaster answers with the person's window-model vector: its own forecast, and
    # its region scaled by their support error.
    f = planned.load(trained_horizon)
    assert one.model_version == f.version and one.embedding_version == stored["version"]
    row = np.concatenate([np.asarray(v, np.float32) for v in now])
    before = np.concatenate([np.asarray(r, np.float32) for r in recent], 1)
    window = np.concatenate([window_of(before[None], row[None], f.config.window)[0], row[None]])
    gains = np.array([[plan.stiffness, plan.damping, plan.force_limit]], np.float32)
    delta = np.asarray(stored["window"]["embedding"], np.float32)
    want, _ = f.forecast(window, np.asarray(plan.reference, np.float32)[None], gains, delta)
    np.testing.assert_allclose(one.positions, want[0], atol=1e-5)
    region = f.region(T, np.sqrt(stored["window"]["support_mse_after"]))
    assert one.region["level"] == many.region["level"] == 0.9
    np.testing.assert_allclose(one.region["radius"], region["radius"], rtol=1e-6)
    assert len(many.region["radius"]) == T and min(many.region["radius"]) > 0


def test_two_plans_give_two_trajectories_and_one_plan_one(served, person):
    client, _, _ = served
    _, now, recent, plan = person
    f = client.predict_horizon("h1", *now, plans=[plan, plan, _moved(plan, 0.01)], recent=recent)
    p = np.asarray(f.positions)
    np.testing.assert_array_equal(p[0], p[1])
    assert np.linalg.norm(p[2, -1] - p[0, -1]) > 1e-4


def test_without_recent_rows_the_one_step_model_is_rolled_out(served, person, trained):
    client, _, _ = served
    _, now, _, plan = person
    f = client.predict_horizon("h1", *now, plan=plan)
    assert f.model_version == Model(trained).version and f.region is None  # a rolled-out model has no regions
    nxt = client.predict("h1", *now)
    np.testing.assert_allclose(f.positions[0], nxt.next_human, atol=1e-6)  # its first step is /predict's answer


def _body(now, plan: Plan, **extra):
    state, robot, human = (np.asarray(v).tolist() for v in now)
    return {"user_id": "h1", "state": state, "robot": robot, "human": human, "plan": plan.body(), **extra}


def test_limits_and_bad_plans_get_their_4xx(served, person):
    client, url, keys = served
    _, now, _, plan = person
    # The forecaster's calibrated steps (T) bound the plan below FASTADAPT_MAX_HORIZON (30).
    long = Plan(np.repeat(np.asarray(plan.reference)[:1], T + 1, 0), plan.stiffness, plan.damping, plan.force_limit)
    cases = {
        "plan.reference": _body(now, long),
        "plans": {**{k: v for k, v in _body(now, plan).items() if k != "plan"}, "plans": [plan.body()] * 5},
    }
    both = _body(now, plan, plans=[plan.body()])
    cases["plans"] = cases["plans"]
    uneven = {k: v for k, v in _body(now, plan).items() if k != "plan"}
    uneven["plans"] = [plan.body(), Plan(np.asarray(plan.reference)[:5], 1, 1, 1).body()]
    neither = {k: v for k, v in _body(now, plan).items() if k != "plan"}
    negative = _body(now, Plan(plan.reference, -1.0, plan.damping, plan.force_limit))
    most = client.model()["horizon"]["max_gains"]
    documented = httpx.get(url + "/openapi.json").json()["paths"]["/predict/horizon"]["post"]["requestBody"]
    plan_schema = documented["content"]["application/json"]["schema"]["properties"]["plan"]["anyOf"][0]
    gains = plan_schema["properties"]["gains"]["properties"]
    assert [gains[k]["maximum"] for k in ("stiffness", "damping", "force_limit")] == most  # the limit a client reads
    stiff = _body(now, Plan(plan.reference, most[0] * 2, plan.damping, plan.force_limit))
    strong = _body(now, Plan(plan.reference, plan.stiffness, plan.damping, most[2] + 1))
    far = _body(now, Plan(np.full((T, 2), 1e9), plan.stiffness, plan.damping, plan.force_limit))
    wide = _body(now, Plan(np.zeros((T, 3)), plan.stiffness, plan.damping, plan.force_limit))
    headers = {"Authorization": f"Bearer {keys['robot']}"}
    for body, field in [
        (cases["plan.reference"], "plan.reference"),
        (cases["plans"], "plans"),
        (both, "plans"),
        (uneven, "plans[1].reference"),
        (neither, "plan"),
        (negative, "plan.gains.stiffness"),
        (stiff, "plan.gains"),
        (strong, "plan.gains"),
        (far, "plan.reference"),
        (wide, "plan.reference"),
    ]:
        r = httpx.post(url + "/predict/horizon", json=body, headers=headers)
        assert r.status_code == 422, (field, r.text)
        assert r.json()["field"] == field, r.json()
    r = httpx.post(url + "/predict/horizon", json={**_body(now, plan), "user_id": "nobody"}, headers=headers)
    assert r.status_code == 404
    big = _body(now, Plan(np.zeros((30, 2)), 1, 1, 1))
    big["padding"] = " " * 70_000
    assert httpx.post(url + "/predict/horizon", json=big, headers=headers).status_code == 413
    with Client(url, keys["dashboard"]) as dashboard, pytest.raises(Forbidden):
        dashboard.predict_horizon("h1", *now, plan=plan)
    with pytest.raises(UnknownUser):
        client.predict_horizon("nobody", *now, plan=plan)
    with pytest.raises(BodyTooLarge):
        client.predict_horizon("h1", *now, plans=[Plan(np.zeros((30, 2)), 1, 1, 1)] * 400)
    spec = httpx.get(url + "/openapi.json", headers=headers).json()
    props = spec["paths"]["/predict/horizon"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert props["properties"]["plans"]["anyOf"][0]["maxItems"] == MAX_PLANS
    assert props["properties"]["plan"]["anyOf"][0]["properties"]["reference"]["maxItems"] == T
    assert client.model()["horizon"]["max_plans"] == MAX_PLANS
    with Client(url, keys["robot"]) as robot:  # a robot reads the limits it must respect
        assert robot.model()["horizon"]["max_horizon"] == T


def test_the_stream_forecasts_from_its_own_rows(served, person, planned_dataset):
    client, _, _ = served
    _, now, recent, plan = person
    over_http = client.predict_horizon("h1", *now, plans=[plan, _moved(plan, 0.005)], recent=recent)
    for binary in (True, False):
        with client.stream("h1", binary=binary) as s:
            for i in range(5):
                s.predict(recent[0][i], recent[1][i], recent[2][i])
            with pytest.raises(BadInput):
                s.forecast(*now, plan=Plan(plan.reference, -1, 1, 1))
            prediction, f = s.forecast(*now, plans=[plan, _moved(plan, 0.005)])
            np.testing.assert_allclose(f.positions, over_http.positions, atol=1e-5)
            np.testing.assert_allclose(f.region["radius"], over_http.region["radius"], rtol=1e-6)
            assert f.model_version == over_http.model_version
            assert len(prediction.next_human) == 2
            assert s.predict(*now).next_human  # the stream goes on


def test_the_async_client_forecasts_too(served, person):
    _, url, keys = served
    _, now, recent, plan = person

    async def run():
        async with AsyncClient(url, keys["robot"]) as c:
            f = await c.predict_horizon("h1", *now, plan=plan, recent=recent)
            s = await c.stream("h1")
            try:
                _, g = await s.forecast(*now, plan=plan)
            finally:
                await s.close()
            return f, g

    f, g = asyncio.run(run())
    assert np.shape(f.positions) == np.shape(g.positions) == (T, 2)


def test_a_server_whose_models_lack_kinematics_answers_501(trained, tmp_path, person):
    stem = tmp_path / "plain"
    for suffix in (".safetensors", ".json"):
        shutil.copy(trained.with_suffix(suffix), stem.with_suffix(suffix))
    doc = json.loads(stem.with_suffix(".json").read_text())
    doc.pop("kinematics")
    stem.with_suffix(".json").write_text(json.dumps(doc))
    _, now, _, plan = person
    settings = dict(checkpoint=stem, window_checkpoint="none", horizon_checkpoint="none")
    with live_server(database_url=f"sqlite:///{tmp_path / 's.db'}", **settings) as (url, keys):
        with Client(url, keys["operator"]) as c:
            d = np.zeros((20, 12), np.float32)
            c.adapt("p", d, np.zeros((20, 2)), np.zeros((20, 2)), np.zeros((20, 2)))
            assert c.model()["horizon"] is None
            with pytest.raises(NoForecasts):
                c.predict_horizon("p", *now, plan=plan)
