"""/predict/stream over a real server, through the client library."""

import base64
import os
import socket
import threading
import time

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from clients.client import ANSWER_HEADER, Client
from clients.errors import BadInput, Forbidden, NotAuthorized, StreamClosed, TooManyStreams, UnknownUser
from tests.service.data import support_of
from tests.service.live import live_server
from tests.service.servers import until


@pytest.fixture(scope="module")
def stream_db(tmp_path_factory, adapt_processes):
    return f"sqlite:///{tmp_path_factory.mktemp('stream') / 's.db'}"


@pytest.fixture(scope="module")
def live(trained, stream_db, adapt_processes):
    """One server for the module (each test has its own people)."""
    settings = {"sync_interval_s": 0.05, "stream_send_timeout_s": 1, "adapt_processes": adapt_processes}
    with live_server(checkpoint=trained, database_url=stream_db, **settings) as (url, keys):
        yield url, keys


@pytest.fixture
def operator(live):
    url, keys = live
    with Client(url, keys["operator"]) as c:
        yield c


def _rows(d, user, n):
    r = np.flatnonzero(d.user == user)[:n]
    return d.state[r], d.robot[r], d.human[r]


@pytest.mark.parametrize("binary", [True, False])
def test_answers_come_in_order_and_match_http(operator, small_dataset, binary):
    s, who = support_of(small_dataset, 5), f"o-{binary}"
    operator.adapt(who, s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _rows(small_dataset, 5, 50)
    with operator.stream(who, binary=binary) as stream:
        got = [stream.predict(state[i], robot[i], human[i]) for i in range(50)]
    assert [p.seq for p in got] == list(range(50))
    for i in (0, 17, 49):
        http = operator.predict(who, state[i], robot[i], human[i])
        assert np.allclose(got[i].next_human, http.next_human, atol=1e-5)
        assert got[i].model_version == http.model_version and got[i].embedding_version == 1


def test_a_re_registration_switches_at_a_message_boundary(operator, small_dataset):
    s, s2 = support_of(small_dataset, 5), support_of(small_dataset, 4)
    operator.adapt("sw", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _rows(small_dataset, 5, 1)
    with operator.stream("sw") as stream:
        assert stream.predict(state[0], robot[0], human[0]).embedding_version == 1
        operator.adapt("sw", s2["state"], s2["robot"], s2["human"], s2["next_human"])
        answers = [stream.predict(state[0], robot[0], human[0]) for _ in range(3)]
    assert [(a.embedding_version, a.switched) for a in answers] == [(2, True), (2, False), (2, False)]


def test_a_delete_closes_the_stream_with_its_code(operator, small_dataset):
    s = support_of(small_dataset, 5)
    operator.adapt("gone", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _rows(small_dataset, 5, 1)
    stream = operator.stream("gone")
    stream.predict(state[0], robot[0], human[0])
    operator.delete("gone")
    time.sleep(0.5)  # the stream is closed without any message of the client
    with pytest.raises(StreamClosed) as e:
        stream.predict(state[0], robot[0], human[0])
    assert e.value.code == 4404


def test_every_bad_frame_is_answered_and_the_stream_lives_on(live, operator, small_dataset):
    url, keys = live
    s = support_of(small_dataset, 5)
    operator.adapt("b", s["state"], s["robot"], s["human"], s["next_human"])
    good = np.concatenate([s["state"][0], s["robot"][0], s["human"][0]]).astype("<f4")
    bad = [
        good[:-1].tobytes(),  # wrong length
        np.where(np.arange(16) == 3, np.nan, good).astype("<f4").tobytes(),  # NaN
        np.where(np.arange(16) == 0, 3e38, good).astype("<f4").tobytes(),  # out of range
        '{"state": "no", "robot": [0, 0], "human": [0, 0]}',  # wrong type
        '{"state": [0.1], "robot": [0, 0], "human": [0, 0]}',  # wrong width
        "not json",
        '{"state": [' + ",".join(["0"] * 12) + '], "robot": [0, 0], "robot": [0, 0], "human": [0, 0]}',
        '{"state": [' + ",".join(["0"] * 12) + '], "r\\u006fbot": [0, 0], "robot": [0, 0], "human": [0, 0]}',
        "{" * 60_000,  # nested past the bound
        "x" * 70_000,  # oversized
    ]
    with connect(
        f"{url.replace('http', 'ws')}/predict/stream?user_id=b",
        additional_headers={"Authorization": f"Bearer {keys['robot']}"},
    ) as ws:
        for frame in bad:
            ws.send(frame)
            answer = ws.recv()
            assert isinstance(answer, str) and '"error":"bad_input"' in answer, (frame[:40], answer)
        ws.send(good.tobytes())
        alive = np.frombuffer(ws.recv(), "<f4", offset=ANSWER_HEADER.size)  # still alive, and right
    http = operator.predict("b", s["state"][0], s["robot"][0], s["human"][0])
    assert np.allclose(alive, http.next_human, atol=1e-5)


@pytest.mark.full
def test_the_handshake_refuses_with_the_apis_errors(live, operator):
    url, keys = live
    with Client(url, "fa_wrong") as stranger, pytest.raises(NotAuthorized):
        stranger.stream("x")
    with Client(url, keys["dashboard"]) as dashboard, pytest.raises(Forbidden):
        dashboard.stream("x")
    with pytest.raises(UnknownUser):
        operator.stream("nobody")
    with pytest.raises(BadInput):
        operator.stream("bad id")


def _raw_stream(url: str, key: str, user: str) -> socket.socket:
    """A WebSocket opened by hand on a socket with a tiny receive buffer, so that nothing (no
    library thread) reads the answers."""
    host, port = url.split("//")[1].split(":")
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((host, int(port)))
    s.sendall(
        f"GET /predict/stream?user_id={user} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}\r\n"
        f"Sec-WebSocket-Version: 13\r\nAuthorization: Bearer {key}\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert b" 101 " in head.split(b"\r\n")[0], head
    return s


def _frame(payload: bytes) -> bytes:
    mask = os.urandom(4)
    masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return bytes([0x82, 0x80 | len(payload)]) + mask + masked


@pytest.mark.full
def test_a_client_that_stops_reading_is_dropped(trained, tmp_path, small_dataset):
    # Unpaced, so that the answers fill the socket's buffers in seconds, not minutes.
    db = f"sqlite:///{tmp_path / 'r.db'}"
    unpaced = {"stream_max_rate_hz": 1e6, "stream_max_bytes_per_s": 1e12}
    with live_server(checkpoint=trained, database_url=db, stream_send_timeout_s=1, **unpaced) as live:
        with Client(live[0], live[1]["operator"]) as operator:
            _stops_reading(live, operator, small_dataset)


def _stops_reading(live, operator, small_dataset):
    url, keys = live
    s = support_of(small_dataset, 5)
    operator.adapt("slow", s["state"], s["robot"], s["human"], s["next_human"])
    row = np.concatenate([s["state"][0], s["robot"][0], s["human"][0]]).astype("<f4").tobytes()
    chunk = _frame(row) * 2000
    open_streams = lambda: next(  # noqa: E731
        float(line.split()[-1])
        for line in httpx.get(url + "/metrics").text.splitlines()
        if line.startswith("fastadapt_streams_open ")
    )
    before = open_streams()
    sock = _raw_stream(url, keys["robot"], "slow")
    sock.settimeout(0.2)
    dropped = lambda: "fastadapt_streams_dropped_total 1.0" in httpx.get(url + "/metrics").text  # noqa: E731
    deadline = time.monotonic() + 120  # a ceiling for a slow machine
    while not dropped():
        assert time.monotonic() < deadline, "the server kept answering a client that does not read"
        try:
            sock.sendall(chunk)  # and never read an answer
        except (TimeoutError, OSError):
            pass  # blocked: the server has stopped reading us
    until(lambda: open_streams() == before)  # and the server let go of it
    sock.close()


@pytest.mark.full
def test_a_flooding_connection_is_paced_and_the_others_are_answered_meanwhile(live, operator, small_dataset):
    url, keys = live
    s = support_of(small_dataset, 5)
    operator.adapt("flood", s["state"], s["robot"], s["human"], s["next_human"])
    row = np.concatenate([s["state"][0], s["robot"][0], s["human"][0]]).astype("<f4").tobytes()
    n, answer_bytes = 3000, 2 + 20 + 8  # a binary answer: frame header, answer header, two float32
    flood = _raw_stream(url, keys["robot"], "flood")
    flood.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    received = []

    def read_all():
        got = 0
        while got < n * answer_bytes:
            got += len(flood.recv(1 << 16))
        received.append(time.monotonic())

    t0 = time.monotonic()
    reader = threading.Thread(target=read_all)
    reader.start()
    flood.sendall(_frame(row) * n)  # every frame at once
    with operator.stream("flood") as other:  # a second connection, one row at a time
        for _ in range(20):
            other.predict(s["state"][1], s["robot"][1], s["human"][1])
        other_done = time.monotonic()
    reader.join(30)
    flood.close()
    assert received, "the flood was not answered in full"
    # At most 2,000 answers a second (the default) after a 10 ms burst: the flood takes 1.5 s or
    # more, and the other connection's 20 answers came back while it was still being answered.
    assert received[0] - t0 >= (n - 20) / 2000
    assert other_done < received[0]


def test_client_errors_for_every_documented_status(live, operator, small_dataset):
    url, keys = live
    s = support_of(small_dataset, 5)
    with Client(url, "fa_nope") as stranger, pytest.raises(NotAuthorized):
        stranger.users()
    with Client(url, keys["robot"]) as robot, pytest.raises(Forbidden) as e:
        robot.users()
    assert e.value.required_roles == ["dashboard", "operator"]
    with pytest.raises(UnknownUser) as e:
        operator.predict("nobody", s["state"][0], s["robot"][0], s["human"][0])
    assert e.value.user_id == "nobody"
    with pytest.raises(BadInput) as e:
        operator.predict("nobody", s["state"][0][:3], s["robot"][0], s["human"][0])
    assert e.value.field == "state"
    operator.adapt("k", s["state"], s["robot"], s["human"], s["next_human"], idempotency_key="same")
    from clients.errors import BodyTooLarge, Conflict

    with pytest.raises(Conflict):
        operator.adapt(
            "k", s["state"][:50], s["robot"][:50], s["human"][:50], s["next_human"][:50], idempotency_key="same"
        )
    with pytest.raises(BadInput) as e:  # within the body limit, over the row limit
        operator.predict_batch("k", np.zeros((10_001, 12)), np.zeros((10_001, 2)), np.zeros((10_001, 2)))
    assert e.value.field == "state"
    with pytest.raises(BodyTooLarge):  # over /predict/batch's 8 MiB
        operator.predict_batch("k", np.full((150_000, 12), 0.5), np.zeros((150_000, 2)), np.zeros((150_000, 2)))


@pytest.mark.full  # a live server or a store upgrade: seconds, in the full suite
def test_one_key_holds_at_most_its_cap_of_streams(trained, small_dataset, tmp_path):
    db = f"sqlite:///{tmp_path / 'cap.db'}"
    with live_server(checkpoint=trained, database_url=db, streams_per_key=2) as (url, keys):
        with Client(url, keys["operator"]) as op:
            s = support_of(small_dataset, 0)
            op.adapt("c", s["state"], s["robot"], s["human"], s["next_human"])
            first, second = op.stream("c"), op.stream("c")
            with pytest.raises(TooManyStreams) as e:
                op.stream("c")
            assert e.value.status == 429 and e.value.code == "too_many_streams"
            with Client(url, keys["robot"]) as robot:  # another key has its own cap
                robot.stream("c").close()
            second.close()
            until(lambda: _opens(op))
            first.close()


def _opens(c) -> bool:
    try:
        c.stream("c").close()
        return True
    except TooManyStreams:
        return False


def test_a_revoked_keys_open_stream_is_closed_with_its_code(live, stream_db, operator, small_dataset):
    from service.store import queries
    from service.store.db import make_engine, session_factory

    url, _ = live
    s = support_of(small_dataset, 3)
    operator.adapt("revoked", s["state"], s["robot"], s["human"], s["next_human"])
    state, robot, human = _rows(small_dataset, 3, 1)
    sessions = session_factory(make_engine(stream_db), write=True)
    with sessions() as session:
        key = queries.create_key(session, "leaving", "robot", "test")
    with Client(url, key) as leaving:
        until(lambda: _opens_with(leaving, "revoked"))  # the key ring has it (the change feed)
        stream = leaving.stream("revoked")
        stream.predict(state[0], robot[0], human[0])
        with sessions() as session:
            queries.revoke_key(session, "leaving", "test")
        with pytest.raises(StreamClosed) as e:
            while True:  # answered until the revocation reaches the stream, then closed
                stream.predict(state[0], robot[0], human[0])
                time.sleep(0.01)
        assert e.value.code == 4401 and "leaving" in e.value.reason


def _opens_with(client, user_id: str) -> bool:
    try:
        client.stream(user_id).close()
        return True
    except NotAuthorized:
        return False
