import json

import numpy as np
import pytest

from models import checkpoint
from tests.postgres import store_engine


def _predict_body(user="zed", state=None):
    return {"user_id": user, "state": state or [0.0] * 12, "robot": [0.0, 0.0], "human": [0.0, 0.0]}


def test_unknown_user_is_404_and_says_to_adapt_first(client):
    r = client.post("/predict", json=_predict_body())
    assert r.status_code == 404
    assert r.json()["error"] == "unknown_user" and "POST /adapt" in r.json()["message"]
    assert client.get("/users/zed").status_code == 404


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda s: s["state"].__setitem__(0, s["state"][0][:5]), "support.state"),
        (lambda s: s.__setitem__("robot", [r + [1.0] for r in s["robot"]]), "support.robot"),
        (lambda s: s.__setitem__("next_human", s["next_human"][:-1]), "support.next_human"),
        (lambda s: s.__setitem__("human", "abc"), "support.human"),
        (lambda s: s.pop("robot"), "support.robot"),
    ],
)
def test_bad_support_shapes_are_422_naming_the_field(client, support, mutate, field):
    s = json.loads(json.dumps(support))
    mutate(s)
    r = client.post("/adapt", json={"user_id": "x", "support": s})
    assert r.status_code == 422, r.text
    assert r.json()["field"].startswith(field), r.json()
    assert client.get("/users").json()["total"] == 0  # nothing was stored


def test_support_size_limits(make_client, support):
    client = make_client(min_support=10, max_support=200)
    small = {k: v[:5] for k, v in support.items()}
    r = client.post("/adapt", json={"user_id": "x", "support": small})
    assert r.status_code == 422 and "10 to 200 rows, got 5" in r.json()["message"]
    r = client.post("/adapt", json={"user_id": "x", "support": support})  # 300 rows
    assert r.status_code == 422 and "got 300" in r.json()["message"]
    empty = {k: [] for k in support}
    assert client.post("/adapt", json={"user_id": "x", "support": empty}).status_code == 422


def test_predict_shape_and_finiteness_errors(client, support):
    client.post("/adapt", json={"user_id": "y", "support": support})
    r = client.post("/predict", json=_predict_body("y", [0.0] * 11))
    assert r.status_code == 422 and r.json()["field"] == "state" and "[12]" in r.json()["message"]
    body = json.dumps(_predict_body("y")).replace('"robot": [0.0, 0.0]', '"robot": [Infinity, 0.0]')
    r = client.post("/predict", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "robot.0"
    r = client.post("/predict/batch", json={"user_id": "y", "state": [], "robot": [], "human": []})
    assert r.status_code == 422 and "got 0" in r.json()["message"]
    r = client.post(
        "/predict/batch",
        json={"user_id": "y", "state": [[0.0] * 12] * 2, "robot": [[0.0] * 2] * 3, "human": [[0.0] * 2] * 2},
    )
    assert r.status_code == 422 and r.json()["field"] == "robot"
    r = client.post("/adapt", json={"user_id": "bad id with spaces", "support": support})
    assert r.status_code == 422 and r.json()["field"] == "user_id"


def test_predict_bodies_that_are_not_the_contract_are_422_naming_the_field(client, support):
    client.post("/adapt", json={"user_id": "y", "support": support})
    for path in ("/predict", "/predict/batch"):
        r = client.post(path, content=b'{"user_id": "y", "state": [', headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["field"] == "body" and "Invalid JSON" in r.json()["message"]
    r = client.post("/predict", json={**_predict_body("y"), "state": ["fast"] + [0.0] * 11})
    assert r.status_code == 422 and r.json()["field"] == "state.0"
    r = client.post("/predict", json={"user_id": "y", "state": [0.0] * 12})
    assert r.status_code == 422 and r.json()["field"] in ("robot", "human") and "required" in r.json()["message"]
    r = client.post("/predict", json={**_predict_body(), "user_id": "no spaces allowed"})
    assert r.status_code == 422 and r.json()["field"] == "user_id"
    assert client.post("/predict", json=_predict_body("y")).status_code == 200


def test_oversized_batch_is_422(make_client, support):
    client = make_client(max_batch=10)
    client.post("/adapt", json={"user_id": "y", "support": support})
    r = client.post(
        "/predict/batch",
        json={"user_id": "y", "state": [[0.0] * 12] * 11, "robot": [[0.0] * 2] * 11, "human": [[0.0] * 2] * 11},
    )
    assert r.status_code == 422 and "1 to 10 rows, got 11" in r.json()["message"]


def test_each_route_has_its_own_body_limit_and_over_it_stores_nothing(make_client, support):
    client = make_client(max_body_bytes=20_000, max_batch_body_bytes=10_000, max_predict_body_bytes=2_000)
    r = client.post("/adapt", json={"user_id": "big", "support": support})
    assert r.status_code == 413 and r.json()["error"] == "body_too_large" and "20000" in r.json()["message"]
    assert client.get("/users").json()["total"] == 0
    big_batch = {"user_id": "big", **{k: support[k] for k in ("state", "robot", "human")}}
    r = client.post("/predict/batch", json=big_batch)  # the hot path reads its body itself
    assert r.status_code == 413 and "10000" in r.json()["message"]
    row = {"user_id": "big", "state": [0.0] * 12, "robot": [0.0] * 2, "human": [0.0] * 2}
    padded = json.dumps(row) + " " * 2_000  # valid JSON, over /predict's limit
    r = client.post("/predict", content=padded, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "2000" in r.json()["message"]
    # Streamed in chunks without a Content-Length: counted as it arrives.
    r = client.post("/predict", content=iter([padded.encode()[:1500], padded.encode()[1500:]]))
    assert r.status_code == 413


def test_embedding_from_another_model_version_is_409(make_client, trained, tmp_path, support):
    client = make_client()
    client.post("/adapt", json={"user_id": "old", "support": support})
    client.__exit__(None, None, None)
    # A retrained model: same architecture, other weights, so another version.
    net, norm, adapt, doc = checkpoint.load(trained)
    for p in net.parameters():
        p.data += 0.01
    other = tmp_path / "retrained"
    new_version = checkpoint.save(other, net, norm, adapt, doc["method"], {"training": doc["training"]})
    c2 = make_client(checkpoint=other)
    r = c2.post("/predict", json=_predict_body("old"))
    assert r.status_code == 409
    j = r.json()
    assert j["embedding_model_version"] == doc["model_version"] and j["model_version"] == new_version
    assert doc["model_version"] in j["message"] and new_version in j["message"]
    # Re-adapting under the new model fixes it.
    assert c2.post("/adapt", json={"user_id": "old", "support": support}).json()["version"] == 2
    assert c2.post("/predict", json=_predict_body("old")).status_code == 200


def test_unsafe_settings_fail_fast(tmp_path, trained):
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="does not exist"):
        Settings(checkpoint=tmp_path / "missing")
    with pytest.raises(ValidationError, match="exceeds max_support"):
        Settings(checkpoint=trained, min_support=100, max_support=10)
    with pytest.raises(ValidationError, match="not a SQLAlchemy URL"):
        Settings(checkpoint=trained, database_url="not a url")
    with pytest.raises(ValidationError):
        Settings(checkpoint=trained, port=70000)


def test_support_set_is_kept_exactly(client, support, store_url):
    from sqlalchemy.orm import Session

    from service.store import queries

    client.post("/adapt", json={"user_id": "kept", "support": support})
    with store_engine(store_url) as engine, Session(engine) as s:
        row = queries.current_embedding(s, "kept")
        back = queries.unpack_support(row)
    for k in support:
        assert np.array_equal(back[k], np.asarray(support[k], np.float32))
