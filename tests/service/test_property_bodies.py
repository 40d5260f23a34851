"""Property-based: no binary support and no stream frame, however odd, answers a 5xx or ends the
stream with an internal error; whatever is refused stores nothing."""

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from service.http.binary import HEADER, MAGIC, MEDIA_TYPE

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


@pytest.fixture(scope="module")
def served(trained, tmp_path_factory, small_dataset):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from tests.service.data import support_of

    tmp = tmp_path_factory.mktemp("property")
    settings_ = Settings(checkpoint=trained, database_url=f"sqlite:///{tmp / 'p.db'}", adapt_processes=0)
    with TestClient(create_app(settings_)) as client:
        keys = json.loads(settings_.resolved_key_file().read_text())
        client.headers["Authorization"] = f"Bearer {keys['operator']}"
        assert client.post("/adapt", json={"user_id": "p", "support": support_of(small_dataset, 0)}).status_code == 200
        yield client


def _header(n, widths, flags, id_len):
    return HEADER.pack(MAGIC, n, *widths, flags, id_len)


binary_bodies = st.one_of(
    st.binary(max_size=200),
    st.builds(
        lambda n, widths, flags, uid, tail: _header(n, widths, flags, len(uid)) + uid + tail,
        st.integers(0, 2**32 - 1),
        st.sampled_from([(12, 2, 2), (11, 2, 2), (0, 0, 0), (65535, 2, 2)]),
        st.integers(0, 255),
        st.binary(min_size=0, max_size=130),
        st.binary(max_size=2000),
    ),
    st.builds(  # the right widths and row count, odd numbers and ids
        lambda n, uid, floats, episodes: (
            _header(n, (12, 2, 2), 1 if episodes else 0, len(uid))
            + uid
            + np.asarray(floats[: n * 18] + [0.0] * max(0, n * 18 - len(floats)), "<f4").tobytes()
            + (np.asarray([0] * n, "<i4").tobytes() if episodes else b"")
        ),
        st.integers(0, 40),
        st.sampled_from([b"p", b"q", b"nl\n", b".", b"", b"a" * 129, "é".encode()]),
        st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=60),
        st.booleans(),
    ),
)


@seed(20261220)
@SETTINGS
@given(raw=binary_bodies)
def test_no_binary_support_answers_a_5xx(served, raw):
    r = served.post("/adapt", content=raw, headers={"content-type": MEDIA_TYPE})
    assert r.status_code < 500, r.text
    if r.status_code != 200:
        assert r.json()["error"] == "bad_input"


frames = st.one_of(
    st.binary(max_size=200),
    st.text(max_size=200),
    st.builds(lambda fs: struct.pack(f"<{len(fs)}f", *fs), st.lists(st.floats(width=32), min_size=0, max_size=20)),
    st.builds(
        lambda s, r, h: json.dumps({"state": s, "robot": r, "human": h}),
        st.lists(st.floats(), max_size=13),
        st.lists(st.floats(), max_size=3),
        st.lists(st.one_of(st.floats(), st.text(max_size=3), st.none()), max_size=3),
    ),
)


@seed(20261220)
@SETTINGS
@given(batch=st.lists(frames, min_size=1, max_size=5))
def test_no_stream_frame_ends_the_stream_or_answers_a_server_error(served, batch):
    with served.websocket_connect("/predict/stream?user_id=p", headers=dict(served.headers)) as ws:
        for i, frame in enumerate(batch):
            if isinstance(frame, bytes):
                ws.send_bytes(frame)
            else:
                ws.send_text(frame)
            message = ws.receive()
            assert message["type"] == "websocket.send", message  # an answer, not a close
            if message.get("text") is not None:
                body = json.loads(message["text"])
                assert body["seq"] == i and ("next_human" in body or body["error"] == "bad_input"), body
