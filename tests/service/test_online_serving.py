"""Online adaptation and regions over a real server: a one-step model and, beside it, a calibrated
window model (the kind a stream is answered by). A stream's online state becomes a new version
only from a key allowed to supply the person, and the next connection starts from it."""

import contextlib
import io

import numpy as np
import pytest

from clients.client import Client
from tests.service.live import live_server
from tests.service.servers import until

pytestmark = pytest.mark.full  # real servers, restarted once on the same store


def _cli(*args) -> str:
    from fastadapt import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(list(args)) == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def served(trained, calibrated_window, tmp_path_factory):
    db = f"sqlite:///{tmp_path_factory.mktemp('online_db') / 's.db'}"
    settings = dict(
        checkpoint=trained, window_checkpoint=str(calibrated_window), database_url=db, stream_max_rate_hz=1e6
    )
    with live_server(**settings):
        pass  # the first start makes the schema and the first keys
    _cli("keys", "--database-url", db, "supplies", "robot", "cell-*")
    other = _cli("keys", "--database-url", db, "create", "--role", "robot", "--name", "visitor").split()[-1]
    with live_server(**settings) as (url, keys), Client(url, keys["operator"]) as operator:
        yield url, keys, other, operator


def _trials(d, user):
    rows = np.flatnonzero(d.user == user)
    eps = np.unique(d.episode[rows])
    support = rows[np.isin(d.episode[rows], eps[:2])]
    return support, rows[d.episode[rows] == eps[2]][:400]


def _register(operator, d, user_id, user):
    s, q = _trials(d, user)
    operator.adapt(user_id, d.state[s], d.robot[s], d.human[s], d.next_human[s], episode=d.episode[s])
    return q


def _stream(url, key, user_id, d, q):
    with Client(url, key) as robot, robot.stream(user_id) as stream:
        return [stream.predict(d.state[i], d.robot[i], d.human[i]) for i in q]


def test_predict_and_the_stream_answer_a_region(served, small_dataset):
    url, keys, visitor, operator = served
    d = small_dataset
    q = _register(operator, d, "cell-region", 1)
    model = operator.model()
    assert model["online"] and model["window_model"]["calibration"]["level"] == 0.9
    bare = operator.predict("cell-region", d.state[q[0]], d.robot[q[0]], d.human[q[0]])
    # The one-step model was not calibrated: its answers say so; the window model's carry a region.
    assert bare.region is None
    # A key that may not supply cell-region: its answers carry regions too, and it is scored apart.
    answers = _stream(url, visitor, "cell-region", d, q[:50])
    assert all(a.region.level == pytest.approx(0.9) and a.region.radius > 0 for a in answers)
    with Client(url, visitor) as robot, robot.stream("cell-region", binary=False) as text:
        assert text.predict(d.state[q[0]], d.robot[q[0]], d.human[q[0]]).region.radius > 0
    # Live quality shows how the regions of the person's own streams (the cell's robot key may supply
    # cell-*) did against the positions that followed.
    _stream(url, keys["robot"], "cell-region", d, q[:50])
    with Client(url, keys["dashboard"]) as dashboard:
        until(lambda: (dashboard.quality("cell-region").get("region") or {}).get("rows") == 49)
        region = dashboard.quality("cell-region")["region"]
        assert dashboard.quality("cell-region")["live_apart"]["visitor"]["rows_scored"] == 49
    assert region["level"] == pytest.approx(0.9) and 0 <= region["coverage"] <= 1 and region["mean_radius"] > 0


def test_a_stream_stores_what_it_learned_and_the_next_connection_starts_from_it(served, small_dataset):
    url, keys, visitor, operator = served
    d = small_dataset
    q = _register(operator, d, "cell-ann", 2)
    # A key not allowed to supply cell-ann: its connection adapts, but nothing is stored.
    _stream(url, visitor, "cell-ann", d, q)
    # The cell's robot key may supply cell-* : its connection's state becomes version 2 at close.
    first = _stream(url, keys["robot"], "cell-ann", d, q)
    assert {a.embedding_version for a in first} == {1}
    until(lambda: operator.user("cell-ann")["current_version"] == 2, timeout=120)
    versions = operator.versions("cell-ann")["embeddings"]
    assert [(v["version"], v["created_by"]) for v in versions] == [(1, "operator"), (2, "robot")]
    made = [e for e in operator.audit()["events"] if e["action"] == "online" and e["target"] == "cell-ann"]
    assert len(made) == 1 and made[0]["actor"] == "robot"
    assert made[0]["detail"]["rows_from"] == "robot" and made[0]["detail"]["online_rows"] == len(q) - 1
    assert made[0]["detail"]["from_version"] == 1
    # Live quality goes on with the version a stream stored (the same vectors); the visitor's rows
    # are scored apart.
    with Client(url, keys["dashboard"]) as dashboard:
        report = dashboard.quality("cell-ann")
    assert report["embedding_version"] == 2 and report["rows_scored"] == len(q) - 1
    assert report["live_apart"]["visitor"]["rows_scored"] == len(q) - 1
    online_rows = [v["window"]["online_rows"] for v in versions]
    assert online_rows[1] == online_rows[0] + len(q) - 1  # the support's rows, then the stream's
    # The next connection reads version 2: it starts from the stored state, not the registration's.
    second = _stream(url, keys["robot"], "cell-ann", d, q)
    assert second[0].embedding_version == 2
    assert second[0].next_human != first[0].next_human
