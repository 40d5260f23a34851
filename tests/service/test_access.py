"""Who may do what: every operation of the OpenAPI document against every kind of key."""

import json
import os
import stat

import pytest

from fastadapt import main
from service.settings import Settings
from service.store import queries
from service.store.db import session_factory
from tests.postgres import store_engine

KINDS = ("none", "unknown", "revoked", "robot", "dashboard", "operator")


def _request(client, method, path, key):
    headers = {"content-type": "application/json"}
    if key is not None:
        headers["Authorization"] = f"Bearer {key}"
    url = path.replace("{user_id}", "nobody")
    body = b"{}" if method in ("post", "put", "patch") else None
    client.headers.pop("Authorization", None)
    return client.request(method.upper(), url, content=body, headers=headers)


@pytest.fixture
def keyed(make_client, store_url):
    client = make_client()
    with store_engine(store_url) as engine:
        sessions = session_factory(engine, write=True)
        with sessions() as s:
            revoked = queries.create_key(s, "old-robot", "robot", "test")
        with sessions() as s:
            assert queries.revoke_key(s, "old-robot", "test")
    client.app.state.services.feed.catch_up()  # what the feed thread does within its interval
    keys = {**client.keys, "none": None, "unknown": "fa_" + "x" * 43, "revoked": revoked}
    return client, keys


def test_every_operation_answers_as_its_roles_promise(keyed):
    client, keys = keyed
    spec = client.app.openapi()
    checked = 0
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            assert "x-roles" in op, f"{method.upper()} {path} declares no roles"
            roles = op["x-roles"]
            for kind in KINDS:
                r = _request(client, method, path, keys[kind])
                # The Open Inference Protocol's errors (/v2) carry the message as `error`, the code as `code`.
                code, message = ("code", "error") if path.startswith("/v2") else ("error", "message")
                where = f"{method.upper()} {path} with {kind} key: {r.status_code} {r.text[:200]}"
                if not roles:
                    assert r.status_code not in (401, 403), where
                elif kind in ("none", "unknown", "revoked"):
                    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", where
                    assert r.json()[code] == "unauthorized" and (keys[kind] or "@@") not in r.text, where
                elif kind in roles:
                    assert r.status_code not in (401, 403), where
                else:
                    assert r.status_code == 403 and kind in r.json()[message], where
                    assert r.json()["required_roles"] == roles, where
                checked += 1
    assert checked >= 10 * len(KINDS)


def test_the_first_start_writes_one_key_per_role_readable_by_the_owner_only(make_client, tmp_path, caplog):
    make_client()
    path = tmp_path / "store.keys.json"
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    keys = json.loads(path.read_text())
    assert set(keys) == {"robot", "dashboard", "operator"}
    assert all(k.startswith("fa_") and len(k) >= 46 for k in keys.values())  # 32 random bytes, base64
    assert str(path) in caplog.text and not any(k in caplog.text for k in keys.values())
    again = make_client()  # a restart makes no new keys
    assert again.keys == keys


def test_keys_cli_creates_lists_and_revokes(make_client, store_url, capsys):
    client = make_client()
    url = store_url
    assert main(["keys", "--database-url", url, "create", "--role", "dashboard", "--name", "wall"]) == 0
    key = capsys.readouterr().out.strip()
    client.app.state.services.feed.catch_up()
    assert client.get("/users", headers={"Authorization": f"Bearer {key}"}).status_code == 200
    assert main(["keys", "--database-url", url, "list"]) == 0
    listing = capsys.readouterr().out
    assert "| wall | dashboard |" in listing and key not in listing
    assert main(["keys", "--database-url", url, "create", "--role", "robot", "--name", "wall"]) == 2
    assert main(["keys", "--database-url", url, "revoke", "wall"]) == 0
    client.app.state.services.feed.catch_up()
    assert client.get("/users", headers={"Authorization": f"Bearer {key}"}).status_code == 401
    assert main(["keys", "--database-url", url, "revoke", "wall"]) == 2  # already revoked
    trail = client.get("/audit").json()["events"]
    assert [(e["action"], e["target"]) for e in trail[:2]] == [("key_revoke", "wall"), ("key_create", "wall")]
    assert all(key not in json.dumps(e) for e in trail)


def test_key_names_are_matched_whole_the_services_own_are_refused_and_cells_end_at_a_separator():
    from service.store.keys import check_key_name, supply_patterns
    from service.values import Caller

    for bad in ("cell-3\n", "live-quality", "first-start", "", "a b", "x" * 65):
        with pytest.raises(ValueError):
            check_key_name(bad)
    check_key_name("cell-3")
    for bad in ("cell1*", "a*b", "**", "cell-*-*"):  # (whitespace around a pattern is trimmed)
        with pytest.raises(ValueError):
            supply_patterns(bad)
    robot = Caller("r", "robot", supply_patterns("cell1-*,bob"))
    assert robot.may_supply("cell1-7") and robot.may_supply("bob")
    assert not robot.may_supply("cell10") and not robot.may_supply("cell1x") and not robot.may_supply("bobby")
    assert Caller("any", "robot", supply_patterns("*")).may_supply("anyone")


def test_a_revoked_key_stops_working_in_a_running_server_within_the_feed_interval(make_client, store_url):
    import time

    client = make_client(sync_interval_s=0.05)
    with store_engine(store_url) as engine, session_factory(engine, write=True)() as s:
        key = queries.create_key(s, "cell-3", "robot", "test")
    auth = {"Authorization": f"Bearer {key}"}
    deadline = time.monotonic() + 120  # a ceiling for the key ring's reload, on a slow machine
    while client.post("/predict", json={}, headers=auth).status_code == 401 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert client.post("/predict", json={}, headers=auth).status_code == 422  # admitted, then bad input
    with store_engine(store_url) as engine, session_factory(engine, write=True)() as s:
        queries.revoke_key(s, "cell-3", "test")
    while client.post("/predict", json={}, headers=auth).status_code != 401 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert client.post("/predict", json={}, headers=auth).status_code == 401


def test_auth_can_be_off_only_on_loopback(trained, tmp_path):
    db = f"sqlite:///{tmp_path / 'x.db'}"
    Settings(checkpoint=trained, database_url=db, auth=False, host="127.0.0.1")
    Settings(checkpoint=trained, database_url=db, auth=False, host="::1")
    with pytest.raises(ValueError, match="loopback"):
        Settings(checkpoint=trained, database_url=db, auth=False, host="0.0.0.0")


def test_with_auth_off_on_loopback_no_key_is_needed(make_client, support):
    client = make_client(auth=False)
    assert not client.keys
    r = client.post("/adapt", json={"user_id": "open", "support": support})
    assert r.status_code == 200 and r.json()["created_by"] == "anonymous"


@pytest.mark.full
def test_no_key_reaches_a_log_line(trained, tmp_path, support, caplog):
    import logging

    import httpx

    from tests.service.live import live_server

    caplog.set_level(logging.DEBUG)
    db = f"sqlite:///{tmp_path / 'logs.db'}"
    with live_server(log_level="debug", checkpoint=trained, database_url=db) as (url, keys):
        spec = httpx.get(url + "/openapi.json").json()
        with httpx.Client(base_url=url) as c:
            op = {"Authorization": f"Bearer {keys['operator']}"}
            c.post("/adapt", json={"user_id": "u", "support": support}, headers=op)
            for path, ops in spec["paths"].items():
                for method in ops:
                    for key in (*keys.values(), "fa_wrong-key-xyz"):
                        body = b"{}" if method == "post" else None
                        headers = {"Authorization": f"Bearer {key}", "content-type": "application/json"}
                        c.request(method.upper(), path.replace("{user_id}", "u"), content=body, headers=headers)
            c.delete("/users/u", headers=op)
    assert "POST /adapt" in caplog.text  # the access log was on
    for key in (*keys.values(), "fa_wrong-key-xyz"):
        assert key not in caplog.text
