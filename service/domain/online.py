"""Online adaptation on a stream connection (models/online.py), and storing what it learned.

Each connection keeps its own copy of the person's adaptable part, started from the stored
version's online state (what registration taught it from the support, or an earlier connection
stored). It answers every row with that copy and the row's region, and learns from the next
row's position. Where the connection's key may supply the person and this process writes, its
state becomes a new version of the person at most every FASTADAPT_ONLINE_STORE_S and when the
connection closes (docs/RESULTS.md §14: a later session that resumes it starts better than the
registration's state); otherwise it serves this connection alone.
"""

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np
from sqlalchemy.exc import SQLAlchemyError

from models.online import OnlineHead, OnlineSettings
from models.window import join_windows
from service.domain.runtime import CachedUser, Runtime
from service.store import queries
from service.store.orm import utcnow
from service.values import Caller, NewEmbedding

log = logging.getLogger("fastadapt")
SETTINGS = OnlineSettings()  # chosen on training people (`fastadapt online --choose`, docs/online/choice.json)


class ConnectionOnline:
    """One stream connection's online state. `answer` gives each row's answer and region;
    `due` says when its state should be stored."""

    def __init__(self, runtime: Runtime, adapt: bool, store_every_s: float):
        self.runtime, self.adapt, self.store_every_s = runtime, adapt, store_every_s
        self.head: OnlineHead | None = None
        self.head_model: str | None = None
        self.user: CachedUser | None = None  # the answering embedding the head was started from
        self.own_version = 0  # the version this connection stored last: its own state, not a switch
        self.stored_updates = 0  # head.updates when last stored
        self.reported = [0, 0.0, 0]  # head.region_tally when last taken
        self.last_store = time.monotonic()

    def predict(
        self, user: CachedUser, past: Sequence[np.ndarray]
    ) -> tuple[CachedUser, np.ndarray, dict | None, np.ndarray]:
        """The answer to the connection's newest row, the last of `past` (its rows in order, one
        episode): (the embedding that answered, the next position, its region, the row's W_h h for
        live quality). The connection feeds a window: the window model answers a person who has
        its embedding."""
        user, folded, h = self.runtime.answering(user, fed=True)
        assert user.bias is not None  # a stream answers only people this model serves
        raw = past[-1]
        x = join_windows(np.stack(list(past)[-h:]), self.runtime.model.dims, h, 1)[0] if h > 1 else raw
        static, a = folded.predict_keeping(user.bias, x)
        nxt, region = self.answer(user, folded, a, raw[-len(static) :], static)
        return user, nxt, region, a

    def answer(self, user: CachedUser, folded, a: np.ndarray, human: np.ndarray, static: np.ndarray):
        """The answer for a row (static: the stored version's own) and its region, or None; the
        previous answer's outcome is this row's position."""
        if self.head is not None:
            self.head.observe(human)
        if user is not self.user:
            self._start(user, folded)
        if self.head is None:
            return static, None
        nxt, radius = self.head.predict(a, human)
        return nxt, {"level": self.head.level, "radius": radius}

    def _start(self, user: CachedUser, folded) -> None:
        head, self.user = self.head, user
        same = user.embedding_version == self.own_version and user.model_version == self.head_model
        if head is not None and user.bias is not None and same:
            head.bias = user.bias
            return  # the version this connection stored: keep learning where it is
        model = self.runtime.window if user.model_version != self.runtime.model.version else self.runtime.model
        calibration = model.calibration if model is not None else None
        if calibration is None or user.bias is None:
            self.head = None
            return
        # Adapted online: the window model, the one the settings were chosen on and whose state a
        # version keeps; any other calibrated model answers with its regions only.
        window = self.runtime.window
        adapt = self.adapt and window is not None and user.model_version == window.version
        settings = SETTINGS if adapt else OnlineSettings(adapt=False)
        self.head = OnlineHead(folded, user.bias, user.support_mse, calibration, settings, user.online)
        self.head_model = user.model_version
        self.stored_updates = self.head.updates
        self.reported = [0, 0.0, 0]

    def take_region(self) -> tuple | None:
        """The regions answered since the last call, for live quality: (version, level, covered,
        radii's sum, outcomes); None when there were none."""
        if self.head is None or self.user is None:
            return None
        now, before = self.head.region_tally, self.reported
        if now[2] == before[2]:
            return None
        self.reported = list(now)
        delta = (now[0] - before[0], now[1] - before[1], now[2] - before[2])
        return (self.user.embedding_version, self.head.level, *delta)

    def pending(self) -> int:
        """Rows learned since the state was last stored (or started), of a state a version keeps:
        the window model's (a version holds its online state beside its vector, orm.Embedding.window)."""
        window = self.runtime.window
        if self.head is None or not self.adapt or window is None or self.head_model != window.version:
            return 0
        return self.head.updates - self.stored_updates

    def due(self) -> bool:
        return self.pending() > 0 and time.monotonic() - self.last_store >= self.store_every_s

    def snapshot(self) -> tuple[CachedUser, dict, int] | None:
        """What to store now: the embedding it started from, the state, and the rows it learned."""
        rows = self.pending()
        if rows == 0 or self.user is None or self.head is None:
            return None
        self.stored_updates, self.last_store = self.head.updates, time.monotonic()
        return self.user, self.head.state(), rows


def store_online(
    sessions: Callable,
    user_id: str,
    base: CachedUser,
    state: dict,
    rows: int,
    caller: Caller,
    keep_versions: int,
    every_s: float,
):
    """The person's current version again, with the window model's online state replaced: a new
    version made by `caller` (the stream's key), its audit naming the rows behind it. None when the
    person moved on meanwhile (deleted or re-adapted), when their newest version is a stream's made
    less than `every_s` ago (at most one a person per interval, whatever the connections and
    processes), or when the store fails: nothing is written then."""
    try:
        with sessions() as s:
            row = queries.embedding_with_support(s, user_id)
            if row is None or row.version != base.embedding_version or not row.window:
                return None
            if "continues" in row.window and (utcnow() - row.created_at).total_seconds() < every_s:
                return None
            window = {**row.window, "online": state, "continues": row.version}
            new = NewEmbedding(
                np.asarray(row.vector),
                row.model_version,
                row.support_mse_before,
                row.support_mse_after,
                queries.unpack_support(row),
                window,
            )
            version = row.version
            detail = {"from_version": version, "online_rows": rows, "rows_from": caller.name}
        with sessions() as s:  # a transaction of its own: only if the person is still at that version
            stored, _ = queries.add_embedding(
                s, user_id, new, caller, keep_versions, action="online", only_if_version=version, detail=detail
            )
        return stored
    except SQLAlchemyError as e:
        log.warning("could not store %s's online state (%s)", user_id, type(e).__name__)
        return None
