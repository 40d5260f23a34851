"""Bodies that would cost the server more than their size: nesting, escaped duplicate keys, strings
where numbers belong, and the binary support form. Each is answered with the right 4xx, and
nothing is stored."""

import json
import struct

import numpy as np
import pytest

from service.errors import BadInput
from service.http.binary import HEADER, MAGIC, MEDIA_TYPE
from service.http.inputs import MAX_DEPTH, MAX_TOKENS, scan_keys

ROW = {"state": [0.0] * 12, "robot": [0.0, 0.0], "human": [0.0, 0.0]}
JSON = {"content-type": "application/json"}


@pytest.fixture
def store_url(tmp_path):
    """SQLite only: parsing does not depend on the store."""
    return f"sqlite:///{tmp_path / 'store.db'}"


@pytest.fixture
def adapted(client, support):
    assert client.post("/adapt", json={"user_id": "p", "support": support}).status_code == 200
    return client


def _stored(client) -> tuple[int, int]:
    """(people, versions)."""
    return client.get("/users").json()["total"], client.get("/dashboard/summary").json()["versions"]


def _escaped_duplicate(body: dict, key: str) -> str:
    """`body` as JSON with `key` written once more before it, its first letter escaped (\\u0073 for s)."""
    escaped = f"\\u{ord(key[0]):04x}{key[1:]}"
    return json.dumps(body).replace(f'"{key}": ', f'"{escaped}": {json.dumps(body[key])}, "{key}": ', 1)


@pytest.mark.parametrize(
    "raw",
    [
        b"{" * (1 << 20),  # 1 MiB of braces
        b'{"user_id": "p", "state": ' + b"[" * 60_000,
        b'{"user_id": "p", "recent": ' + b'{"a": ' * 10_000,
        b'{"user_id": "p", "state": [' + b'"a", ' * 10_000 + b'"a"]}',
        b'{"user_id": "p", "state": [' + b"[" * 50 + b"]" * 50 + b"]}",
        b'{"user_id": "' + b'\\"' * 20_000,  # a string that never ends
        b'"' * 60_000,
        b'{"a": 0, ' * 5_000 + b"}",
    ],
)
def test_hostile_predict_bodies_are_refused_with_a_4xx(adapted, raw):
    r = adapted.post("/predict", content=raw, headers=JSON)
    over = len(raw) > 64 * 1024  # /predict's limit: over it 413 before parsing, else 422 from the parser
    assert (r.status_code, r.json()["error"]) == ((413, "body_too_large") if over else (422, "bad_input")), r.text


def test_scan_bounds_are_the_documented_ones():
    with pytest.raises(BadInput, match="nested over"):
        scan_keys(b'{"a": ' * (MAX_DEPTH + 1))
    scan_keys(b'{"a": ' * MAX_DEPTH)  # at the bound: left to the parser
    with pytest.raises(BadInput, match=f"over {MAX_TOKENS} strings"):
        scan_keys(b"[" + b'"x",' * MAX_TOKENS + b'"x"]')
    scan_keys(b'{"a": "' + b"{" * 10_000 + b'"}')  # braces inside a string are text


@pytest.mark.parametrize("key", ["user_id", "state", "robot", "human"])
def test_escaped_duplicate_keys_are_refused_on_predict(adapted, key):
    raw = _escaped_duplicate({"user_id": "p", **ROW}, key)
    r = adapted.post("/predict", content=raw, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == key, r.text


def test_escaped_duplicate_keys_are_refused_in_nested_objects_and_batches(adapted):
    recent = {"state": [[0.0] * 12], "robot": [[0.0] * 2], "human": [[0.0] * 2]}
    raw = json.dumps({"user_id": "p", **ROW, "recent": recent})
    raw = raw.replace('"recent": {"state": ', '"recent": {"st\\u0061te": [], "state": ', 1)
    r = adapted.post("/predict", content=raw, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == "state"
    batch = {"user_id": "p", **{k: [v] for k, v in ROW.items()}}
    for key in batch:
        r = adapted.post("/predict/batch", content=_escaped_duplicate(batch, key), headers=JSON)
        assert r.status_code == 422 and r.json()["field"] == key


def test_an_escaped_second_user_id_cannot_store_under_one_id_and_serve_another(client, support):
    raw = json.dumps({"user_id": "alice", "support": support})
    raw = raw.replace('"user_id": "alice"', '"user\\u005fid": "alice", "user_id": "mallory"')
    r = client.post("/adapt", content=raw, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == "user_id"
    r = client.post("/adapt", content=_escaped_duplicate({"user_id": "a", "support": support}, "support"), headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == "support"
    for key in ("state", "robot", "human", "next_human"):
        raw = '{"user_id": "alice", "support": ' + _escaped_duplicate(support, key) + "}"
        r = client.post("/adapt", content=raw, headers=JSON)
        assert r.status_code == 422 and r.json()["field"] == key, (key, r.text)
    assert _stored(client) == (0, 0)


def _binary(user_id: str, support: dict, episodes=None, widths=(12, 2, 2)) -> bytes:
    rows = np.concatenate([np.asarray(support[k], "<f4") for k in ("state", "robot", "human", "next_human")], 1)
    uid = user_id.encode()
    head = HEADER.pack(MAGIC, len(rows), *widths, 1 if episodes is not None else 0, len(uid))
    tail = np.asarray(episodes, "<i4").tobytes() if episodes is not None else b""
    return head + uid + rows.tobytes() + tail


def test_the_binary_support_gives_the_embedding_of_the_json_one(client, support):
    j = client.post("/adapt", json={"user_id": "j", "support": support}).json()
    r = client.post("/adapt", content=_binary("b", support), headers={"content-type": MEDIA_TYPE})
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["user_id"] == "b" and b["n_support"] == j["n_support"] == len(support["state"])
    assert np.allclose(b["embedding"], j["embedding"], atol=1e-5)
    assert b["support_mse_after"] == pytest.approx(j["support_mse_after"], rel=1e-4)
    # Episode ids travel too, and readapt reads the stored support back.
    episodes = [i // 100 for i in range(len(support["state"]))]
    r = client.post("/adapt", content=_binary("e", support, episodes), headers={"content-type": MEDIA_TYPE})
    assert r.status_code == 200 and client.post("/users/e/readapt").status_code == 200


def test_bad_binary_supports_are_refused_and_store_nothing(client, support):
    good = _binary("b", support)
    n = len(support["state"])
    bad = {
        "short header": good[:10],
        "wrong magic": b"XXXX" + good[4:],
        "wrong widths": _binary("b", support, widths=(11, 2, 2)),
        "truncated rows": good[:-4],
        "trailing bytes": good + b"\0\0\0\0",
        "bad id": _binary("b/../c", support),
        "unknown flag": good[:14] + bytes([2]) + good[15:],
        "episodes out of range": _binary("b", support, [2**30] * n),
        "too few rows": _binary("b", {k: v[:3] for k, v in support.items()}),
        "no rows": _binary("b", {k: np.zeros((0, len(v[0]))) for k, v in support.items()}),
        "more rows than the limit": HEADER.pack(MAGIC, 2**32 - 1, 12, 2, 2, 0, 1) + b"b",
        "an id with a final newline": _binary("nl\n", support),
        "an id that is not ASCII": _binary("b\u00e9", support),
        "a NaN": good[:-4] + struct.pack("<f", float("nan")),
    }
    for why, raw in bad.items():
        r = client.post("/adapt", content=raw, headers={"content-type": MEDIA_TYPE})
        assert r.status_code == 422 and r.json()["error"] == "bad_input", why
    assert _stored(client) == (0, 0)
    # Each refusal is audited under the id the body named, where it named a valid one.
    events = client.get("/audit", params={"limit": 100}).json()["events"]
    targets = [e["target"] for e in events if e["action"] == "adapt"]
    assert targets.count("b") == len(bad) - 5 and targets.count("") == 5


def test_recent_rows_are_checked_whatever_the_model(adapted):
    """The shipped kind of model reads no `recent`, yet the schema states its widths, count and range."""
    wide = {"state": [[0.0] * 3], "robot": [[0.0] * 2], "human": [[0.0] * 2]}
    r = adapted.post("/predict", json={"user_id": "p", **ROW, "recent": wide})
    assert r.status_code == 422 and r.json()["field"] == "recent.state"
    huge = {"state": [[1e30] * 12], "robot": [[0.0] * 2], "human": [[0.0] * 2]}
    assert adapted.post("/predict", json={"user_id": "p", **ROW, "recent": huge}).status_code == 422
    many = {k: [v] * 101 for k, v in ROW.items()}
    r = adapted.post("/predict", json={"user_id": "p", **ROW, "recent": many})
    assert r.status_code == 422 and "at most 100 rows" in r.json()["message"]
    ok = {k: [v] * 3 for k, v in ROW.items()}
    assert adapted.post("/predict", json={"user_id": "p", **ROW, "recent": ok}).status_code == 200


def test_a_large_batch_is_answered_like_a_small_one(adapted, small_dataset):
    """Over 64 KiB a batch is parsed off the event loop (here a thread; a worker process in the
    servers of test_planes.py) and predicted in a thread: the answers are the same."""
    rows = np.flatnonzero(small_dataset.user == 5)[:400]
    body = {"user_id": "p", **{k: getattr(small_dataset, k)[rows].tolist() for k in ROW}}
    assert len(json.dumps(body)) > 64 * 1024
    big = adapted.post("/predict/batch", json=body).json()["next_human"]
    small = {"user_id": "p", **{k: v[:50] for k, v in body.items() if k != "user_id"}}
    assert np.allclose(adapted.post("/predict/batch", json=small).json()["next_human"], big[:50], atol=1e-6)
    assert len(big) == 400


def test_a_json_support_needs_one_episode_id_per_row(client, support):
    episode = [0] * (len(support["state"]) - 1)
    r = client.post("/adapt", json={"user_id": "e", "support": {**support, "episode": episode}})
    assert r.status_code == 422 and r.json()["field"] == "support.episode"
    assert _stored(client) == (0, 0)
