"""Each person's prediction error, live, in this process: the streams it answers are scored as they
run (models/quality.py), in memory only. A delete or a new embedding version starts a person over.

Every process scores its own streams: a person streamed to two processes has two books, and the
quality route says which process answered (docs/OPERATIONS.md, "Live quality").
"""

import itertools
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
from sqlalchemy.exc import SQLAlchemyError

from models.contract import INPUTS
from models.quality import EpisodeScorer, PersonQuality, QualitySettings, RowBuffer, Scoring
from service.domain.runtime import CachedUser, Runtime
from service.errors import ServiceError
from service.store import queries

log = logging.getLogger("fastadapt.quality")


class LiveQuality:
    def __init__(
        self,
        runtime: Runtime,
        settings: QualitySettings,
        on_drift: Callable[[str, str, dict], None] = lambda user_id, event, report: None,
        on_scored: Callable[[int, float | None], None] = lambda rows, ratio: None,
        clock: Callable[[], float] = time.monotonic,
    ):
        """Called on the scoring thread: `on_drift(user_id, "entered" | "left", report)`, and
        `on_scored(rows, live MSE ÷ support MSE or None)` after each batch (for the metrics)."""
        self.runtime, self.s, self.clock = runtime, settings, clock
        self.on_drift, self.on_scored = on_drift, on_scored
        self.enabled = True
        # Each model's own: a stream's rows are scored by the model that answered them.
        self.scorings = {runtime.model.version: Scoring.of(runtime.model, runtime.folded)}
        if runtime.window is not None:
            self.scorings[runtime.window.version] = Scoring.of(runtime.window, runtime.window_folded)
        self.people: dict[str, PersonQuality] = {}
        self.buffers: dict[str, RowBuffer] = {}
        self._episodes = itertools.count(1)
        self._lock = threading.Lock()  # the loop scores; the feed's thread forgets deleted people

    def connection(self, user_id: str, user: CachedUser) -> "StreamScoring":
        """A new stream connection: its own episode, never paired with another's rows."""
        if not self.enabled:
            return NoScoring()
        scorer = self.scorings[self.runtime.model.version].scorer(self.s.batch_rows)  # the rows' layout: both models'
        return StreamScoring(self, user_id, user.embedding_version, next(self._episodes), scorer)

    def score(self, user_id: str, user: CachedUser, episode: int, scorer: EpisodeScorer) -> None:
        """Score the rows whose follower has arrived."""
        scored = self.scorings[user.model_version].score(scorer)
        if scored is None:
            return
        raw, following, adapted, population = scored
        now = self.clock()
        with self._lock:
            person = self.people.get(user_id)
            if person is None or person.version != user.embedding_version:
                person = self.people[user_id] = PersonQuality(user.embedding_version, user.support_mse, self.s, now)
            buffer = self.buffers.get(user_id)
            if buffer is None:
                buffer = self.buffers[user_id] = RowBuffer(self.s.buffer_rows)
            buffer.extend(now, raw, following, episode)
            event = person.add(now, adapted, population)
            live, _, rows = person.live(now)
        ratio = live / user.support_mse if rows >= self.s.min_rows and user.support_mse > 0 else None
        self.on_scored(len(adapted), ratio)
        if event is not None:
            self.on_drift(user_id, event, self.report(user_id))

    def streamed(self, user_id: str) -> CachedUser:
        """The embedding a stream answers a person with (the window model's, where they have one)."""
        return self.runtime.answering(self.runtime.cached(user_id), fed=True)[0]

    def forget(self, user_id: str) -> None:
        with self._lock:
            self.people.pop(user_id, None)
            self.buffers.pop(user_id, None)

    def report(self, user_id: str) -> dict:
        """What GET /users/{id}/quality answers (the person must be served: the caller checks)."""
        now, user = self.clock(), self.streamed(user_id)
        with self._lock:
            person, buffer = self.people.get(user_id), self.buffers.get(user_id)
            if person is not None and person.version != user.embedding_version:
                person = None  # scored under an older version: nothing yet for this one
            live, population, rows = person.live(now) if person else (None, None, 0)
            state = person.state(now) if person else "no_data"
            return {
                "user_id": user_id,
                "embedding_version": user.embedding_version,
                "support_mse": user.support_mse,
                "live_mse": live,
                "live_mse_population": population,
                "live_gain": None if not population else 1 - live / population,
                "rows_in_window": rows,
                "rows_scored": person.scored if person else 0,
                "scored_for_s": None if person is None or person.since is None else now - person.since,
                "drift": {
                    "state": state,
                    "for_s": None if person is None or person.drift_since is None else now - person.drift_since,
                    "factor": self.s.drift_factor,
                    "hold_s": self.s.drift_hold_s,
                },
                "window_s": self.s.window_s,
                "buffered_rows": len(buffer) if buffer else 0,
            }

    def everyone(self) -> list[dict]:
        """Every person this process has scored and still serves, in drift first."""
        out = []
        for user_id in list(self.people):
            try:
                out.append(self.report(user_id))
            except ServiceError:  # deleted or moved to another model meanwhile
                continue
        return sorted(out, key=lambda r: (r["drift"]["state"] != "drift", r["user_id"]))

    def in_drift(self) -> int:
        return sum(p.in_drift for p in list(self.people.values()))

    def live_support(self, user_id: str) -> dict[str, np.ndarray]:
        """The buffered rows as a support set: the data contract's arrays and an episode id per
        row (one per stream connection, so a history model's windows restart there). A person in
        drift gives only the rows since it began (what they are like now)."""
        with self._lock:
            buffer, person = self.buffers.get(user_id), self.people.get(user_id)
            since = person.onset if person is not None and person.in_drift and person.onset is not None else -np.inf
            x, following, episode = buffer.arrays(since) if buffer else (None, None, None)
        if x is None or not len(x):
            return {}
        d = self.runtime.model.dims
        cut = np.cumsum([d[g] for g in INPUTS])[:-1]
        state, robot, human = np.split(x, cut, axis=1)
        return {"state": state, "robot": robot, "human": human, "next_human": following, "episode": episode}


class StreamScoring:
    """One connection's part: each answered row is held until the next one arrives; every
    `batch_rows` rows (and when the connection's watcher asks, and at its end) they are scored."""

    def __init__(self, book: LiveQuality, user_id: str, version: int, episode: int, scorer: EpisodeScorer):
        self.book, self.user_id, self.version, self.episode, self.scorer = book, user_id, version, episode, scorer

    def add(self, raw: np.ndarray, a: np.ndarray, prediction: np.ndarray, user: CachedUser) -> None:
        """`a`: the answer's W_h h (models/folded.py `predict_keeping`)."""
        if user.embedding_version != self.version:  # re-registered mid-stream: start over
            self.scorer.restart()
            self.version = user.embedding_version
        if self.scorer.add(raw, a, prediction):
            self.book.score(self.user_id, user, self.episode, self.scorer)

    def flush(self) -> None:
        try:
            user = self.book.streamed(self.user_id)
        except ServiceError:  # deleted or moved to another model: nothing to score for
            return
        if user.embedding_version == self.version:
            self.book.score(self.user_id, user, self.episode, self.scorer)


class NoScoring:
    """FASTADAPT_LIVE_QUALITY=false: the stream scores nothing."""

    def add(self, raw, a, prediction, user) -> None:
        pass

    def flush(self) -> None:
        pass


def record_drift(sessions, user_id: str, event: str, report: dict) -> None:
    """The audit event of entering or leaving drift (where the store can take it: the state and its
    counter change either way)."""
    detail = {k: report[k] for k in ("embedding_version", "live_mse", "support_mse", "rows_in_window")}
    try:
        with sessions() as s, s.begin():
            queries.audit(s, "live-quality", "drift", user_id, event, detail)
    except SQLAlchemyError as e:
        log.warning("audit: could not record %s drifting (%s)", user_id, type(e).__name__)
