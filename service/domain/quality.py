"""Each person's prediction error, live, in this process: the streams it answers are scored as they
run (models/quality.py), in memory only. A delete or a new embedding version starts a person over.
Rows become a stored support only from keys allowed to supply that person (service/store/keys.py).

Every process scores its own streams: a person streamed to two processes has two books, and the
quality route says which process answered (docs/OPERATIONS.md, "Live quality").
"""

import asyncio
import itertools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sqlalchemy.exc import SQLAlchemyError

from models.contract import INPUTS
from models.quality import EpisodeScorer, QualitySettings, RowBuffer, Scoring, UserQuality
from service.domain.runtime import CachedUser, Runtime
from service.errors import CannotReadapt, ServiceError
from service.store import queries

log = logging.getLogger("fastadapt.quality")


class LiveQuality:
    """Every person's book (live scores, drift state) and the ring of their latest rows, each row
    with the key and connection that sent it. Bounded: a person idle for `retention_s` is dropped
    (oldest first, in time order, so the cost is per person dropped), and all rings of a process
    hold at most `process_rows` rows (the idlest person's ring goes first). A delete or a new
    version starts a person over; a tombstone keeps a stream that raced a delete from bringing
    the old version's rows back."""

    def __init__(
        self,
        runtime: Runtime,
        settings: QualitySettings,
        on_drift: Callable[["LiveQuality", str, str, dict], None] = lambda books, user_id, event, report: None,
        on_scored: Callable[[int, float | None], None] = lambda rows, ratio: None,
        clock: Callable[[], float] = time.monotonic,
        may_supply: Callable[[str, str], bool] = lambda key_name, user_id: True,
    ):
        """Called on the scoring thread: `on_drift(these books, user_id, "entered" | "left", report)`, and
        `on_scored(rows, live MSE ÷ support MSE or None)` after each batch (for the metrics).
        `may_supply(key name, person)`: whose rows are the person's own (the key ring's grants); the
        rows of other keys are scored apart, and no drift, audit or re-adaptation rests on them."""
        self.runtime, self.s, self.clock = runtime, settings, clock
        self.on_drift, self.on_scored, self.may_supply = on_drift, on_scored, may_supply
        self.enabled = True
        # Each model's own: a stream's rows are scored by the model that answered them.
        self.scorings = {runtime.model.version: Scoring.of(runtime.model, runtime.folded)}
        if runtime.window is not None:
            self.scorings[runtime.window.version] = Scoring.of(runtime.window, runtime.window_folded)
        self.users: OrderedDict[str, UserQuality] = OrderedDict()  # least recently scored first
        self.buffers: OrderedDict[str, RowBuffer] = OrderedDict()  # the same order
        self.implausible: dict[str, dict[int, int]] = {}  # person → source → rows refused as implausible
        self.drifting: set[str] = set()
        # Person → source → the live scores of a key that may not supply them: reported, never tested.
        self.apart: OrderedDict[str, dict[int, UserQuality]] = OrderedDict()  # least recently scored first
        self._tombstones: OrderedDict[str, tuple[int, float]] = OrderedDict()  # person → (version, when)
        self._sources: dict[str, int] = {}  # key name → its number in the rings
        self._names: list[str] = []
        self._episodes = itertools.count(1)
        self._lock = threading.Lock()  # the loop scores; the feed's thread forgets and expires

    def connection(self, user_id: str, user: CachedUser, key_name: str = "anonymous") -> "StreamScoring | NoScoring":
        """A new stream connection: its own episode, never paired with another's rows; its rows
        carry the key's name."""
        if not self.enabled:
            return NoScoring()
        scorer = self.scorings[self.runtime.model.version].scorer(self.s.batch_rows)  # the rows' layout: both models'
        with self._lock:
            source = self._sources.get(key_name)
            if source is None:
                source = self._sources[key_name] = len(self._names)
                self._names.append(key_name)
        return StreamScoring(self, user_id, user.embedding_version, next(self._episodes), scorer, source)

    def score(self, user_id: str, user: CachedUser, episode: int, scorer: EpisodeScorer, source: int = 0) -> None:
        """Score the rows whose follower has arrived."""
        scored = self.scorings[user.model_version].score(scorer)
        if scored is None:
            return
        raw, following, adapted, population = scored
        now = self.clock()
        own = self.may_supply(self._name(source), user_id)
        with self._lock:
            ended = self._tombstones.get(user_id)
            if ended is not None and user.embedding_version <= ended[0]:
                return  # scored for a version deleted meanwhile
            if not own:
                self._score_apart(user_id, user, source, now, adapted, population)
                self._expire(now)
                return
            book = self.users.get(user_id)
            if book is not None and _goes_on(book.version, user):
                book.version = user.embedding_version
            if book is None or book.version != user.embedding_version:
                book = self.users[user_id] = UserQuality(user.embedding_version, user.support_mse, self.s, now)
                self.buffers.pop(user_id, None)  # a new version starts the rows over too
                self.implausible.pop(user_id, None)
            self.users.move_to_end(user_id)
            self._keep(user_id, now, raw, following, population, user.support_mse, episode, source)
            event = book.add(now, adapted, population)
            (self.drifting.add if book.in_drift else self.drifting.discard)(user_id)
            live, _, rows = book.live(now)
            self._expire(now)
        ratio = (
            live / user.support_mse if live is not None and rows >= self.s.min_rows and user.support_mse > 0 else None
        )
        self.on_scored(len(adapted), ratio)
        if event is not None:
            self.on_drift(self, user_id, event, self.report(user_id))

    def _name(self, source: int) -> str:
        return self._names[source] if source < len(self._names) else "anonymous"

    def _score_apart(self, user_id: str, user: CachedUser, source: int, now: float, adapted, population) -> None:
        """A non-supplying key's rows: their live error, by key, and nothing else (no drift test, no
        buffered rows, no regions in the person's book)."""
        by_source = self.apart.setdefault(user_id, {})
        self.apart.move_to_end(user_id)
        book = by_source.get(source)
        if book is None or (book.version != user.embedding_version and not _goes_on(book.version, user)):
            book = by_source[source] = UserQuality(user.embedding_version, user.support_mse, self.s, now)
        book.version = user.embedding_version
        book.add(now, adapted, population)

    def _keep(self, user_id, now, raw, following, population, support_mse, episode, source) -> None:
        """Buffer the rows the served model finds plausible: a row whose population (φ = 0) error
        is `implausible_factor` times the person's support MSE or more is counted, not kept."""
        if self.s.buffer_rows <= 0:
            return
        if support_mse > 0:
            ok = population < self.s.implausible_factor * support_mse
            if not ok.all():
                refused = self.implausible.setdefault(user_id, {})
                refused[source] = refused.get(source, 0) + int((~ok).sum())
                raw, following = raw[ok], following[ok]
        if not len(raw):
            return
        buffer = self.buffers.get(user_id)
        if buffer is None:
            while self.buffers and (len(self.buffers) + 1) * self.s.buffer_rows > self.s.process_rows:
                self.buffers.popitem(last=False)  # the idlest person's ring
            buffer = self.buffers[user_id] = RowBuffer(self.s.buffer_rows)
        self.buffers.move_to_end(user_id)
        buffer.extend(now, raw, following, episode, source)

    def expire(self) -> None:
        """Drop whoever has been idle past the retention (the feed's thread calls it every sync,
        so an idle process gives its memory back)."""
        with self._lock:
            self._expire(self.clock())

    def _expire(self, now: float) -> None:
        old = now - self.s.retention_s
        while self.users and next(iter(self.users.values())).last < old:
            self._drop(next(iter(self.users)))
        while self.apart and max(b.last for b in next(iter(self.apart.values())).values()) < old:
            self.apart.popitem(last=False)
        while self._tombstones and next(iter(self._tombstones.values()))[1] < old:
            self._tombstones.popitem(last=False)

    def _drop(self, user_id: str) -> None:
        self.users.pop(user_id, None)
        self.buffers.pop(user_id, None)
        self.implausible.pop(user_id, None)
        self.drifting.discard(user_id)

    def streamed(self, user_id: str) -> CachedUser:
        """The embedding a stream answers a person with (the window model's, where they have one)."""
        return self.runtime.answering(self.runtime.cached(user_id), fed=True)[0]

    def forget(self, user_id: str, up_to_version: int = 2**62) -> None:
        """A delete: the book and rows go, and rows of a version up to `up_to_version` still in
        flight are never kept."""
        with self._lock:
            self._drop(user_id)
            self.apart.pop(user_id, None)
            self._tombstones[user_id] = (up_to_version, self.clock())
            self._tombstones.move_to_end(user_id)

    def report(self, user_id: str) -> dict:
        """What GET /users/{id}/quality answers (the person must be served: the caller checks)."""
        now, user = self.clock(), self.streamed(user_id)
        with self._lock:
            book, buffer = self.users.get(user_id), self.buffers.get(user_id)
            if book is not None and book.version != user.embedding_version and not _goes_on(book.version, user):
                book, buffer = None, None  # scored under an older version: nothing yet for this one
            live, population, rows = book.live(now) if book else (None, None, 0)
            state = book.state(now) if book else "no_data"
            by_source = {self._names[k]: n for k, n in buffer.source_counts().items()} if buffer else {}
            implausible = {self._names[k]: n for k, n in self.implausible.get(user_id, {}).items()} if book else {}
            apart = {}
            for k, theirs in self.apart.get(user_id, {}).items():
                if theirs.version == user.embedding_version or _goes_on(theirs.version, user):
                    mse, mse_population, n = theirs.live(now)
                    apart[self._names[k]] = {
                        "live_mse": mse,
                        "live_mse_population": mse_population,
                        "rows_in_span": n,
                        "rows_scored": theirs.scored,
                    }
            return {
                "user_id": user_id,
                "embedding_version": user.embedding_version,
                "support_mse": user.support_mse,
                "live_mse": live,
                "live_mse_population": population,
                "live_gain": None if not population or live is None else 1 - live / population,
                "rows_in_span": rows,
                "rows_scored": book.scored if book else 0,
                "scored_for_s": None if book is None or book.since is None else now - book.since,
                "idle_s": None if book is None else now - book.last,
                "drift": {
                    "state": state,
                    "for_s": None if book is None or book.drift_since is None else now - book.drift_since,
                    "readapt_helps": self._signal(book.helps if book else None),
                    "error_rose": self._signal(book.rose if book else None),
                },
                "span_s": self.s.span_s,
                "buffered_rows": len(buffer) if buffer else 0,
                "buffered_by": by_source,
                "refused_implausible": implausible,
                "live_apart": apart,
                "region": book.region_live(now) if book else None,
            }

    def add_region(self, user_id, version, level, covered, radius_sum, rows, source: int = 0) -> None:
        """A stream's regions and how many covered (service/domain/online.py `take_region`); a
        non-supplying key's stay out of the person's book."""
        if not self.may_supply(self._name(source), user_id):
            return
        with self._lock:
            book = self.users.get(user_id)
            if book is not None and book.version == version:
                book.add_region(self.clock(), level, covered, radius_sum, rows)

    def _signal(self, test) -> dict:
        learned = test is not None and test.mean is not None
        return {
            "signal": bool(test and test.alarm),
            "cusum": test.sum if learned else None,
            "level": test.mean if learned else None,
            "h": self.s.cusum_h,
        }

    def page(self, offset: int, limit: int) -> tuple[list[dict], int]:
        """A page of everyone this process has scored and still serves: those in drift first (by
        id), then the most recently scored first; and how many there are. It costs what its page
        and offset hold, not what the process holds."""
        with self._lock:
            drifting = sorted(self.drifting)
            total = len(self.users)
            rest = itertools.islice(
                (u for u in reversed(self.users) if u not in self.drifting),
                max(0, offset - len(drifting)),
                max(0, offset + limit - len(drifting)),
            )
            ids = drifting[offset : offset + limit] + list(rest)
        out = []
        for user_id in ids[:limit]:
            try:
                out.append(self.report(user_id))
            except ServiceError:  # deleted or moved to another model meanwhile
                continue
        return out, total

    def in_drift(self) -> int:
        return len(self.drifting)

    def live_support(self, user_id: str, may_supply: Callable[[str], bool]) -> "LiveSupport":
        """The buffered rows of keys that `may_supply` this person as a support set: the data
        contract's arrays and an episode per row, renumbered from 0 (one per stream connection,
        so a window model's windows restart there). A person in drift gives only the rows since
        it began (what they are like now). With the rows each key gave and each key refused."""
        with self._lock:
            buffer, book = self.buffers.get(user_id), self.users.get(user_id)
            since = book.onset if book is not None and book.in_drift and book.onset is not None else -np.inf
            x, following, episode, source = (buffer or RowBuffer(0)).rows(since)
            names = list(self._names)
            implausible = {names[k]: n for k, n in self.implausible.get(user_id, {}).items()}
        allowed = {k: may_supply(names[k]) for k in np.unique(source).tolist()}
        ok = np.array([allowed[k] for k in source.tolist()], bool) if len(source) else np.zeros(0, bool)
        used = self._count_in(names, source[ok])
        refused = {name: {"rows": n, "why": "not_allowed"} for name, n in self._count_in(names, source[~ok]).items()}
        for name, n in implausible.items():
            refused.setdefault(name, {"rows": 0, "why": "implausible"})["implausible_rows"] = n
        if not ok.any():
            return LiveSupport({}, used, refused)
        x, following, episode = x[ok], following[ok], np.unique(episode[ok], return_inverse=True)[1]
        d = self.runtime.model.dims
        cut = np.cumsum([d[g] for g in INPUTS])[:-1]
        state, robot, human = np.split(x, cut, axis=1)
        arrays = {"state": state, "robot": robot, "human": human, "next_human": following, "episode": episode}
        return LiveSupport(arrays, used, refused)

    @staticmethod
    def _count_in(names: list[str], sources: np.ndarray) -> dict[str, int]:
        keys, counts = np.unique(sources, return_counts=True)
        return {names[k]: int(n) for k, n in zip(keys.tolist(), counts.tolist(), strict=True)}


@dataclass(frozen=True)
class LiveSupport:
    """A support set from live rows, with the rows each key supplied to it (`used`) and the rows of
    keys refused, by key, with why (`not_allowed`; `implausible_rows` counts those never kept)."""

    arrays: dict[str, np.ndarray]
    used: dict[str, int]
    refused: dict[str, dict]


class StreamScoring:
    """One connection's part: each answered row is held until the next one arrives; every
    `batch_rows` rows (and when the connection's watcher asks, and at its end) they are scored."""

    def __init__(self, book: LiveQuality, user_id: str, version: int, episode: int, scorer: EpisodeScorer, source=0):
        self.book, self.user_id, self.version, self.episode, self.scorer = book, user_id, version, episode, scorer
        self.source = source

    def add(self, raw: np.ndarray, a: np.ndarray, prediction: np.ndarray, user: CachedUser) -> None:
        """`a`: the answer's W_h h (models/folded.py `predict_keeping`)."""
        if user.embedding_version != self.version:
            if not _goes_on(self.version, user):  # re-registered mid-stream: start over
                self.scorer.restart()
            self.version = user.embedding_version
        if self.scorer.add(raw, a, prediction):
            self.book.score(self.user_id, user, self.episode, self.scorer, self.source)

    def region(self, tally: tuple | None) -> None:
        """A region tally (version, level, covered, radii's sum, outcomes) for the person's book."""
        if tally is not None:
            version, level, covered, radius_sum, rows = tally
            self.book.add_region(self.user_id, version, level, covered, radius_sum, rows, self.source)

    def flush(self) -> None:
        try:
            user = self.book.streamed(self.user_id)
        except ServiceError:  # deleted or moved to another model: nothing to score for
            return
        if user.embedding_version == self.version:
            self.book.score(self.user_id, user, self.episode, self.scorer, self.source)


def _goes_on(version: int, user: CachedUser) -> bool:
    """Whether `user` is a version a stream stored from `version` (the same vectors, a new online
    state): live quality goes on with it rather than starting the person over."""
    return user.continues == version


class NoScoring:
    """FASTADAPT_LIVE_QUALITY=false: the stream scores nothing."""

    def add(self, raw, a, prediction, user) -> None: ...

    def region(self, tally) -> None: ...

    def flush(self) -> None: ...


async def allowed_live_support(quality: LiveQuality, keys, sessions, user_id: str) -> tuple[dict, dict]:
    """A person's live rows as (support arrays, the audit detail naming the keys and rows behind
    it), only where every row the support would take came from keys allowed to supply them (`keys`:
    the process's KeyRing): rows of another key in the span mean the live data, and perhaps the
    drift that asked for it, are not the person's. Each refused key is audited under its own name;
    CannotReadapt says why nothing was made."""
    found = quality.live_support(user_id, lambda key_name: keys.may_supply(key_name, user_id))
    if found.refused:
        await asyncio.get_running_loop().run_in_executor(None, record_refusals, sessions, user_id, found.refused)
    foreign = sorted(k for k, why in found.refused.items() if why["rows"])
    if foreign:  # the rows this support would come from are mixed with, or caused by, another key's
        raise CannotReadapt(
            user_id,
            f"live rows of {user_id!r} came from keys not allowed to supply them ({', '.join(foreign)}): none become "
            "their support; an operator allows a key with `fastadapt keys supplies`",
        )
    if not found.arrays and found.refused:
        raise CannotReadapt(
            user_id, f"every live row of {user_id!r} was implausible for the served model: none were kept"
        )
    return found.arrays, {"live_rows": found.used}


def record_refusals(sessions, user_id: str, refused: dict[str, dict]) -> None:
    """One audit event per key whose live rows a support set refused, under that key's name."""
    try:
        with sessions() as s, s.begin():
            for key_name, why in refused.items():
                queries.audit(s, key_name, "live_support", user_id, "refused", why)
    except SQLAlchemyError as e:
        log.warning("audit: could not record the live rows refused for %s (%s)", user_id, type(e).__name__)


def record_drift(sessions, user_id: str, event: str, report: dict) -> None:
    """The audit event of entering or leaving drift (where the store can take it: the state and its
    counter change either way)."""
    detail = {k: report[k] for k in ("embedding_version", "live_mse", "support_mse", "rows_in_span")}
    try:
        with sessions() as s, s.begin():
            queries.audit(s, "live-quality", "drift", user_id, event, detail)
    except SQLAlchemyError as e:
        log.warning("audit: could not record %s drifting (%s)", user_id, type(e).__name__)
