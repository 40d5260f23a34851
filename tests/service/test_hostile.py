"""Inputs that cannot hurt: each case a probe of the service found once, with the fix's effect."""

import json
import re
from datetime import datetime

import numpy as np
import pytest
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from fastadapt import main
from service.store.db import make_engine

ROW = {"state": [0.0] * 12, "robot": [0.0, 0.0], "human": [0.0, 0.0]}
JSON = {"content-type": "application/json"}


@pytest.fixture
def adapted(client, support):
    assert client.post("/adapt", json={"user_id": "p", "support": support}).status_code == 200
    return client


def _total(client):
    return client.get("/users").json()["total"]


@pytest.mark.parametrize("value", [1e308, -1e308, 3e38, 1e39, 1e20])
def test_numbers_beyond_the_models_range_are_422_not_500(adapted, value):
    for group in ("state", "robot", "human"):
        body = {"user_id": "p", **ROW, group: [value] * len(ROW[group])}
        r = adapted.post("/predict", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["field"] == group and "must lie within" in r.json()["message"]
        batch = {"user_id": "p", **{k: [v] for k, v in body.items() if k != "user_id"}}
        assert adapted.post("/predict/batch", json=batch).status_code == 422


def test_the_range_is_stated_in_model_and_in_the_schema(adapted):
    bounds = adapted.get("/model").json()["input_bounds"]
    assert set(bounds) == {"state", "robot", "human", "next_human"} and all(b > 0 for b in bounds.values())
    spec = adapted.app.openapi()
    row = spec["paths"]["/predict"]["post"]["requestBody"]["content"]["application/json"]["schema"]["properties"]
    assert row["state"]["items"]["maximum"] == bounds["state"] and row["state"]["minItems"] == 12
    # Just inside the range answers; just outside does not.
    inside = {"user_id": "p", **ROW, "robot": [bounds["robot"] * 0.999, 0.0]}
    r = adapted.post("/predict", json=inside)
    assert r.status_code == 200 and all(np.isfinite(r.json()["next_human"]))
    outside = {"user_id": "p", **ROW, "robot": [bounds["robot"] * 1.001, 0.0]}
    assert adapted.post("/predict", json=outside).status_code == 422


def test_an_absurd_support_is_refused_and_nothing_stored(client, support):
    s = json.loads(json.dumps(support))
    s["state"] = [[1e30] * 12 for _ in s["state"]]
    r = client.post("/adapt", json={"user_id": "huge", "support": s})
    assert r.status_code == 422 and r.json()["field"] == "support.state"
    assert _total(client) == 0


def test_supports_at_the_edge_of_the_range_store_only_finite_numbers(client, support):
    bounds = client.get("/model").json()["input_bounds"]
    s = {g: [[bounds[g]] * len(row) for row in rows] for g, rows in support.items()}
    r = client.post("/adapt", json={"user_id": "edge", "support": s})
    # Every value at the model's bound is inside the range: it is stored, and only finite numbers.
    assert r.status_code == 200, r.text
    stored = client.get("/users/edge").json()["current"]
    assert all(np.isfinite(stored["embedding"]))
    assert np.isfinite(stored["support_mse_before"]) and np.isfinite(stored["support_mse_after"])


def test_a_huge_offset_is_422_not_500(client):
    r = client.get("/users", params={"offset": 9223372036854775808})
    assert r.status_code == 422 and r.json()["field"] == "offset"
    assert client.get("/audit", params={"offset": 2**63}).status_code == 422


@pytest.mark.parametrize(
    "raw, field",
    [
        ('{"user_id": "p", "state": ["0.1",0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0]}', "state.0"),
        ('{"user_id": "p", "state": [true,0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0]}', "state.0"),
        ('{"user_id": "p", "state": [0,0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0], "x": 1}', "x"),
        (
            '{"user_id": "p", "user_id": "q", "state": [0,0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0]}',
            "user_id",
        ),
        ('{"user_id": 7, "state": [0,0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0]}', "user_id"),
        (  # a duplicate inside a nested object; `state` outside it is another object's key
            '{"user_id": "p", "state": [0,0,0,0,0,0,0,0,0,0,0,0], "robot": [0,0], "human": [0,0], '
            '"recent": {"state": [], "robot": [], "human": [], "human": []}}',
            "human",
        ),
    ],
)
def test_strict_json_no_coercion_no_duplicate_keys(adapted, raw, field):
    r = adapted.post("/predict", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and r.json()["error"] == "bad_input"


def test_duplicate_keys_in_a_support_are_refused(client, support):
    raw = json.dumps({"user_id": "d", "support": support})
    raw = raw.replace('"robot": ', '"robot": [[0, 0]], "robot": ', 1)
    r = client.post("/adapt", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "robot" and _total(client) == 0


@pytest.mark.parametrize("media", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data", ""])
def test_a_body_that_is_not_json_is_415(client, support, media):
    raw = json.dumps({"user_id": "csrf", "support": support})
    headers = {"content-type": media} if media else {}
    r = client.post("/adapt", content=raw, headers=headers)
    assert r.status_code == 415 and r.json()["error"] == "unsupported_media_type"
    assert client.post("/predict", content=json.dumps({"user_id": "x", **ROW}), headers=headers).status_code == 415
    assert _total(client) == 0


def test_json_with_a_charset_is_json(adapted):
    raw = json.dumps({"user_id": "p", **ROW})
    assert adapted.post("/predict", content=raw, headers={"content-type": "application/json; charset=utf-8"}).is_success


def test_router_errors_are_in_the_documented_form_and_allow_lists_every_method(client):
    r = client.get("/nothing-here")
    assert r.status_code == 404 and set(r.json()) == {"error", "message"} and r.json()["error"] == "not_found"
    r = client.put("/users/alice")
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed"
    assert {"GET", "DELETE"} <= {m.strip() for m in r.headers["allow"].split(",")}
    assert client.get("/docs").status_code == 404  # no Swagger UI from a CDN


def test_timestamps_are_rfc3339_with_a_zone_and_in_order(client, support):
    client.post("/adapt", json={"user_id": "t", "support": support})
    client.post("/adapt", json={"user_id": "t", "support": support})
    u = client.get("/users/t").json()
    stamps = [u["created_at"], u["updated_at"], u["current"]["created_at"]]
    for s in stamps:
        assert re.search(r"(\+00:00|Z)$", s), s
    created, updated = (datetime.fromisoformat(s) for s in stamps[:2])
    assert created <= updated
    first = client.get("/users").json()["users"][0]
    assert datetime.fromisoformat(first["created_at"]) <= datetime.fromisoformat(first["updated_at"])


def test_the_schema_states_what_the_server_enforces(client):
    spec = client.app.openapi()
    body = spec["paths"]["/adapt"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    state = body["properties"]["support"]["properties"]["state"]
    assert (state["minItems"], state["maxItems"]) == (10, 10_000)
    assert state["items"]["minItems"] == state["items"]["maxItems"] == 12
    batch = spec["paths"]["/predict/batch"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert (batch["properties"]["robot"]["minItems"], batch["properties"]["robot"]["maxItems"]) == (1, 10_000)
    assert body["additionalProperties"] is False


def test_readyz_names_no_driver_detail_and_sees_a_deleted_database(client, tmp_path, store_url):
    if not store_url.startswith("sqlite"):
        pytest.skip("deleting the database file is a SQLite case; PostgreSQL's outage test is test_outage.py")
    assert client.get("/readyz").json()["status"] == "ready"
    client.app.state.services.engine.dispose()
    for suffix in ("", "-wal", "-shm"):
        (tmp_path / f"store.db{suffix}").unlink(missing_ok=True)
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["status"] == "unavailable"
    assert "schema" in r.json()["reason"] and "sqlite" not in r.text.lower()


def test_sql_errors_carry_no_parameters(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'p.db'}")
    with engine.begin() as c:
        c.execute(text("CREATE TABLE t (x TEXT UNIQUE)"))
        c.execute(text("INSERT INTO t VALUES (:v)"), {"v": "secret-user-id"})
    with pytest.raises(IntegrityError) as e, engine.begin() as c:
        c.execute(text("INSERT INTO t VALUES (:v)"), {"v": "secret-user-id"})
    assert "secret-user-id" not in str(e.value)


def test_a_bad_database_url_stops_serve_with_one_line(capsys):
    assert main(["serve", "--database-url", "postgresql+psycopg://nobody@127.0.0.1:1/none"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: FASTADAPT_DATABASE_URL: cannot open the database") and len(err.splitlines()) == 1


def test_history_is_kept_to_the_retention_and_paginated(make_client, support):
    client = make_client(keep_versions=3)
    for _ in range(5):
        assert client.post("/adapt", json={"user_id": "r", "support": support}).status_code == 200
    page = client.get("/users/r/embeddings").json()
    assert page["total"] == 3 and [e["version"] for e in page["embeddings"]] == [3, 4, 5]
    page = client.get("/users/r/embeddings", params={"offset": 1, "limit": 1}).json()
    assert [e["version"] for e in page["embeddings"]] == [4] and page["total"] == 3


def test_trusted_hosts_and_cors_allow_list(make_client):
    client = make_client(trusted_hosts=["testserver"], cors_origins=["http://dash.example"])
    assert client.get("/healthz").status_code == 200
    assert client.get("/healthz", headers={"host": "evil.example"}).status_code == 400
    ok = client.get("/healthz", headers={"origin": "http://dash.example"})
    assert ok.headers["access-control-allow-origin"] == "http://dash.example"
    other = client.get("/healthz", headers={"origin": "http://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def test_an_id_with_a_final_newline_is_refused_in_every_path(adapted):
    """Python's `$` matches before a final newline; every check matches the whole id."""
    assert adapted.post("/adapt", json={"user_id": "nl\n", "support": {}}).status_code == 422
    for path in ("/users/p%0A", "/users/p%0A/embeddings", "/users/p%0A/quality", "/users/p%0A/similar"):
        r = adapted.get(path)
        assert r.status_code == 422 and r.json()["field"] == "user_id", path
    assert adapted.get("/users/p").status_code == 200


def test_the_readapt_body_is_parsed_strictly(adapted):
    r = adapted.post("/users/p/readapt", content=b'{"source": "live", "source": "stored"}', headers=JSON)
    assert r.status_code == 422 and "twice" in r.json()["message"]
    assert adapted.post("/users/p/readapt", content=b'{"source": "x"}', headers=JSON).status_code == 422
    assert adapted.post("/users/p/readapt", content=b"{", headers=JSON).status_code == 422
    assert adapted.post("/users/p/readapt", content=b"source=stored").status_code == 415
    assert adapted.get("/users/p").json()["current"]["version"] == 1  # none of them made a version
    assert adapted.post("/users/p/readapt").status_code == 200  # no body: the stored support


def test_the_other_slash_form_is_404_never_a_redirect_built_from_host(adapted):
    r = adapted.get("/users/", headers={"host": "evil.example"}, follow_redirects=False)
    assert r.status_code == 404 and "location" not in r.headers


def test_nothing_after_a_query_mark_reaches_the_log():
    import logging

    from service.http.observe import WithholdQueries

    key = "fa_secret"
    for args in (("GET", f"/predict/stream?user_id=x'&key={key}"), ("GET", f'/p?a="b"&key={key}')):
        record = logging.LogRecord("uvicorn.access", logging.INFO, "", 0, '%s "%s"', args, None)
        WithholdQueries().filter(record)
        assert key not in record.getMessage()
    msg = logging.LogRecord("uvicorn.error", logging.INFO, "", 0, f"open /s?user_id=x'&key={key} now", None, None)
    WithholdQueries().filter(msg)
    assert key not in msg.getMessage() and msg.getMessage().endswith(" now")
