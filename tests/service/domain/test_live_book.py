"""The live-quality book without HTTP: provenance of buffered rows, the races of a delete and of a
new version with a stream, retention and the per-process bound (service/domain/quality.py)."""

from datetime import UTC, datetime

import numpy as np
import pytest

from models.api import Model
from models.quality import QualitySettings
from service.domain.quality import LiveQuality
from service.domain.runtime import Models, NewVersion, Runtime


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def model(trained):
    return Model(trained)


@pytest.fixture
def book(model):
    runtime = Runtime(Models(model), 1, 1)
    clock = Clock()
    settings = QualitySettings(buffer_rows=50, batch_rows=8, retention_s=60, process_rows=200)
    live = LiveQuality(runtime, settings, clock=clock)
    return runtime, live, clock


def _register(runtime: Runtime, user_id: str, version: int, support_mse: float = 1.0) -> None:
    phi = [0.0] * runtime.model.embedding_dim
    runtime.remember(NewVersion(user_id, version, runtime.model.version, phi, datetime.now(UTC), support_mse))


def _stream(runtime, live, user_id, rows: int, key="robot", scale=1.0, seed=0):
    """`rows` consecutive rows of one connection, answered and scored as the stream route does."""
    rng = np.random.default_rng(seed)
    width = sum(runtime.model.dims[g] for g in ("state", "robot", "human"))
    user = live.streamed(user_id)
    scoring = live.connection(user_id, user, key)
    for _ in range(rows):
        x = (scale * rng.standard_normal((1, width)) * 1e-3).astype(np.float32)
        nxt, a = runtime.folded.predict_keeping(runtime.cached(user_id).bias, x)
        scoring.add(x[0], a[0], nxt[0], runtime.cached(user_id))
    scoring.flush()
    return scoring


def test_rows_carry_their_key_and_only_allowed_keys_supply(book):
    runtime, live, _ = book
    _register(runtime, "p", 1)
    _stream(runtime, live, "p", 21, key="robot-a")
    _stream(runtime, live, "p", 11, key="robot-b", seed=1)
    assert live.report("p")["buffered_by"] == {"robot-a": 20, "robot-b": 10}
    found = live.live_support("p", lambda key: key == "robot-b")
    assert found.used == {"robot-b": 10} and found.refused == {"robot-a": {"rows": 20, "why": "not_allowed"}}
    assert len(found.arrays["state"]) == 10 and set(found.arrays["episode"].tolist()) == {0}  # renumbered
    both = live.live_support("p", lambda key: True)
    assert sorted(set(both.arrays["episode"].tolist())) == [0, 1] and both.used == {"robot-a": 20, "robot-b": 10}
    assert live.live_support("p", lambda key: False).arrays == {}


def test_implausible_rows_are_counted_never_kept(book):
    runtime, live, _ = book
    _register(runtime, "p", 1, support_mse=1e-6)
    _stream(runtime, live, "p", 31, scale=1e6)  # far outside anything the population model predicts
    q = live.report("p")
    assert q["buffered_rows"] == 0 and q["refused_implausible"] == {"robot": 30} and q["rows_scored"] == 30
    assert live.live_support("p", lambda key: True).refused == {
        "robot": {"rows": 0, "why": "implausible", "implausible_rows": 30}
    }


def test_a_delete_during_a_send_leaves_no_rows(book):
    runtime, live, _ = book
    _register(runtime, "p", 1)
    user = live.streamed("p")
    scoring = live.connection("p", user, "robot")
    width = sum(runtime.model.dims[g] for g in ("state", "robot", "human"))
    for i in range(5):
        x = np.full((1, width), 1e-3 * i, np.float32)
        nxt, a = runtime.folded.predict_keeping(user.bias, x)
        scoring.add(x[0], a[0], nxt[0], user)
    runtime.forget("p", 1)  # the delete lands between the send and its scoring (the feed tells both)
    live.forget("p", 1)
    live.score("p", user, scoring.episode, scoring.scorer, scoring.source)  # the batch still in flight
    assert "p" not in live.users and "p" not in live.buffers
    _register(runtime, "p", 2)  # registered again: a new version starts clean, and is scored
    assert live.report("p")["buffered_rows"] == 0
    _stream(runtime, live, "p", 6)
    assert live.report("p")["buffered_rows"] == 5


def test_a_new_version_during_a_stream_starts_the_book_and_the_rows_over(book):
    runtime, live, _ = book
    _register(runtime, "p", 1)
    _stream(runtime, live, "p", 21)
    assert live.report("p")["buffered_rows"] == 20
    _register(runtime, "p", 2)
    q = live.report("p")
    assert q["embedding_version"] == 2 and q["buffered_rows"] == 0 and q["rows_scored"] == 0
    _stream(runtime, live, "p", 4)
    assert live.report("p")["buffered_rows"] == 3 and live.live_support("p", lambda k: True).used == {"robot": 3}


@pytest.mark.full  # a population's worth of books
def test_ten_thousand_people_streamed_once_leave_nothing_after_the_retention(book):
    runtime, live, clock = book
    for i in range(10_000):
        _register(runtime, f"p{i}", 1)
        _stream(runtime, live, f"p{i}", 3, seed=i)
        clock.now += 0.001
    assert len(live.users) == 10_000
    held = sum(b.nbytes for b in live.buffers.values())
    assert len(live.buffers) * live.s.buffer_rows <= live.s.process_rows  # the per-process bound
    assert held <= live.s.process_rows * 200  # ring bytes: the bound's rows of this model's width
    page, total = live.page(0, 5)
    assert total == 10_000 and [q["user_id"] for q in page] == [f"p{i}" for i in range(9_999, 9_994, -1)]
    clock.now += 61
    live.expire()
    assert not live.users and not live.buffers and not live.implausible and not live.drifting
