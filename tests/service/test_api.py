import json
import math
import threading

import numpy as np

from models.api import Model
from tests.service.data import support_of


def _one(d, row):
    return {"state": d.state[row].tolist(), "robot": d.robot[row].tolist(), "human": d.human[row].tolist()}


def test_adapt_then_predict(client, support, small_dataset, trained):
    r = client.post("/adapt", json={"user_id": "alice", "support": support})
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["embedding"]) == 32 and body["version"] == 1 and body["n_support"] == 300
    assert body["support_mse_after"] < body["support_mse_before"]
    model = Model(trained)
    assert body["model_version"] == model.version

    row = int(np.flatnonzero(small_dataset.user == 5)[500])
    p = client.post("/predict", json={"user_id": "alice", **_one(small_dataset, row)})
    assert p.status_code == 200, p.text
    out = p.json()
    assert out["embedding_version"] == 1 and out["model_version"] == model.version
    d = small_dataset
    expect = model.predict(
        np.array(body["embedding"]), d.state[row : row + 1], d.robot[row : row + 1], d.human[row : row + 1]
    )[0]
    assert np.allclose(out["next_human"], expect, atol=1e-6)
    # The prediction is a real one: close to the true next position, far closer than the step size.
    err, step = np.abs(np.array(out["next_human"]) - d.next_human[row]), np.abs(d.next_human[row] - d.human[row])
    assert np.all(err < np.maximum(step, 1e-5))


def test_predict_batch_keeps_order(client, support, small_dataset):
    client.post("/adapt", json={"user_id": "bob", "support": support})
    rows = np.flatnonzero(small_dataset.user == 5)[600:650]
    d = small_dataset
    batch = {
        "user_id": "bob",
        "state": d.state[rows].tolist(),
        "robot": d.robot[rows].tolist(),
        "human": d.human[rows].tolist(),
    }
    r = client.post("/predict/batch", json=batch)
    assert r.status_code == 200, r.text
    got = np.array(r.json()["next_human"])
    assert got.shape == (50, 2)
    for i in (0, 17, 49):
        one = client.post("/predict", json={"user_id": "bob", **_one(d, int(rows[i]))}).json()["next_human"]
        assert np.allclose(got[i], one, atol=1e-6)


def test_embedding_survives_a_restart(make_client, support, small_dataset):
    first = make_client()
    emb = first.post("/adapt", json={"user_id": "carol", "support": support}).json()
    row = int(np.flatnonzero(small_dataset.user == 5)[10])
    before = first.post("/predict", json={"user_id": "carol", **_one(small_dataset, row)}).json()
    first.__exit__(None, None, None)
    second = make_client()
    after = second.post("/predict", json={"user_id": "carol", **_one(small_dataset, row)}).json()
    assert after == before
    assert second.get("/users/carol").json()["current"]["embedding"] == emb["embedding"]


def test_second_adapt_makes_version_two_and_keeps_history(client, small_dataset):
    d = small_dataset
    one = client.post("/adapt", json={"user_id": "dave", "support": support_of(d, 4, 300, 0)}).json()
    two = client.post("/adapt", json={"user_id": "dave", "support": support_of(d, 4, 300, 2000)}).json()
    assert (one["version"], two["version"]) == (1, 2)
    assert one["embedding"] != two["embedding"]
    hist = client.get("/users/dave/embeddings").json()["embeddings"]
    assert [h["version"] for h in hist] == [1, 2] and hist[0]["embedding"] == one["embedding"]
    detail = client.get("/users/dave").json()
    assert detail["current_version"] == 2 and detail["current"] == two  # the same answer, however encoded
    p = client.post("/predict", json={"user_id": "dave", **_one(d, 3)}).json()
    assert p["embedding_version"] == 2


def test_users_are_listed_in_pages_and_can_be_deleted(client, support, small_dataset):
    for name in ("u1", "u2", "u3"):
        assert client.post("/adapt", json={"user_id": name, "support": support}).status_code == 200
    page = client.get("/users", params={"limit": 2}).json()
    assert page["total"] == 3 and [u["user_id"] for u in page["users"]] == ["u1", "u2"]
    page2 = client.get("/users", params={"limit": 2, "offset": 2}).json()
    assert [u["user_id"] for u in page2["users"]] == ["u3"]
    assert client.delete("/users/u2").status_code == 204
    assert client.get("/users/u2").status_code == 404
    assert client.get("/users/u2/embeddings").status_code == 404
    assert client.post("/predict", json={"user_id": "u2", **_one(small_dataset, 0)}).status_code == 404
    assert client.delete("/users/u2").status_code == 404
    assert client.get("/users").json()["total"] == 2


def test_model_and_health(client):
    m = client.get("/model").json()
    assert m["method"] == "ours" and m["embedding_dim"] == 32
    assert m["dims"] == {"state": 12, "robot": 2, "human": 2} and m["adaptation"]["steps"] == 5
    assert m["training"]["steps"] == 300
    assert client.get("/healthz").json() == {"status": "alive"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["model_version"] == m["model_version"]


def test_concurrent_adapts_leave_a_consistent_history(client, small_dataset):
    results, errors = [], []

    def go(i):
        r = client.post("/adapt", json={"user_id": "erin", "support": support_of(small_dataset, 3, 100, 100 * i)})
        (results if r.status_code == 200 else errors).append(r)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, [e.text for e in errors]
    assert sorted(r.json()["version"] for r in results) == list(range(1, 9))
    hist = client.get("/users/erin/embeddings").json()["embeddings"]
    assert [h["version"] for h in hist] == list(range(1, 9))
    by_version = {r.json()["version"]: r.json()["embedding"] for r in results}
    assert all(h["embedding"] == by_version[h["version"]] for h in hist)
    assert client.get("/users/erin").json()["current_version"] == 8
    # The in-memory cache follows the newest version, whatever order the requests finished in.
    assert client.post("/predict", json={"user_id": "erin", **_one(small_dataset, 0)}).json()["embedding_version"] == 8


def test_nan_in_json_is_refused(client, support):
    bad = json.loads(json.dumps(support))
    bad["robot"][3][1] = math.nan
    r = client.post(
        "/adapt", content=json.dumps({"user_id": "nan", "support": bad}), headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    assert r.json()["field"] == "support.robot.3.1" and "finite" in r.json()["message"]
    assert client.get("/users").json()["total"] == 0
