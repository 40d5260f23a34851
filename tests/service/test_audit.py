"""The audit trail, who made each version, and idempotent /adapt."""

import json


def _adapt(client, support, user="a", **headers):
    return client.post("/adapt", json={"user_id": user, "support": support}, headers=headers)


def test_every_write_is_in_the_trail_with_its_key_and_outcome(make_client, support):
    client = make_client()
    robot = {"Authorization": f"Bearer {client.keys['robot']}"}
    assert _adapt(client, support).status_code == 200
    bad = {**support, "robot": support["robot"][:-1]}
    assert _adapt(client, bad, user="b").status_code == 422
    assert client.delete("/users/a").status_code == 204
    assert client.delete("/users/a").status_code == 404
    assert _adapt(client, support, user="c", **robot).status_code == 403  # refused before it is a write
    events = client.get("/audit").json()
    got = [(e["actor"], e["action"], e["target"], e["outcome"]) for e in reversed(events["events"])]
    assert got[-4:] == [
        ("operator", "adapt", "a", "ok"),
        ("operator", "adapt", "b", "bad_input"),
        ("operator", "delete", "a", "ok"),
        ("operator", "delete", "a", "unknown_user"),
    ]
    assert all(k not in json.dumps(events) for k in client.keys.values())
    page = client.get("/audit", params={"offset": 1, "limit": 2}).json()
    assert [e["id"] for e in page["events"]] == [e["id"] for e in events["events"][1:3]]
    dashboard = {"Authorization": f"Bearer {client.keys['dashboard']}"}
    assert client.get("/audit", headers=dashboard).status_code == 403  # operators only


def test_each_version_names_the_key_that_made_it(client, support):
    _adapt(client, support, user="who")
    assert client.get("/users/who").json()["current"]["created_by"] == "operator"
    assert client.get("/users/who/embeddings").json()["embeddings"][0]["created_by"] == "operator"


def test_a_retry_with_the_same_idempotency_key_gets_the_same_answer_and_no_new_version(client, support):
    first = _adapt(client, support, user="i", **{"Idempotency-Key": "req-1"})
    again = _adapt(client, support, user="i", **{"Idempotency-Key": "req-1"})
    assert first.status_code == again.status_code == 200 and first.json() == again.json()
    assert client.get("/users/i").json()["current_version"] == 1
    other = _adapt(client, support, user="i", **{"Idempotency-Key": "req-2"})
    assert other.json()["version"] == 2
    changed = {**support, "human": [[x + 1e-3 for x in r] for r in support["human"]]}
    conflict = _adapt(client, changed, user="i", **{"Idempotency-Key": "req-1"})
    assert conflict.status_code == 409 and conflict.json()["error"] == "idempotency_conflict"
    assert client.get("/users/i").json()["current_version"] == 2
    assert _adapt(client, support, user="i", **{"Idempotency-Key": "has space"}).status_code == 422


def test_a_person_registered_again_after_a_delete_gets_new_version_numbers(client, support, small_dataset):
    from tests.service.data import support_of

    _adapt(client, support, user="v")
    _adapt(client, support, user="v")
    client.delete("/users/v")
    assert client.get("/users/v").status_code == 404
    assert client.get("/users").json()["total"] == 0
    r = _adapt(client, support_of(small_dataset, 4), user="v")
    assert r.json()["version"] == 3  # never 1 again: a cache keyed on the version cannot confuse them
    row = {k: support["state"][0] if k == "state" else support[k][0] for k in ("state", "robot", "human")}
    p = client.post("/predict", json={"user_id": "v", **row}).json()
    assert p["embedding_version"] == 3
