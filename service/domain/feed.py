"""Keeps a process's memory (embeddings, keys) in step with the store, whoever wrote to it.

Every write appends to the `changes` table in its own transaction. A background thread reads the
changes after the last one it applied: on SQLite every `sync_interval_s`; on PostgreSQL as soon
as a NOTIFY arrives, with the same read every `sync_interval_s` as the backstop for a dropped
notification connection. So a change reaches every process within about one interval on SQLite
and within milliseconds on PostgreSQL (docs/BENCHMARKS.md measures both).
"""

import logging
import threading
from collections.abc import Callable

from sqlalchemy import Connection, Engine
from sqlalchemy.orm import Session, sessionmaker

from service.domain.access import KeyRing
from service.domain.runtime import Runtime
from service.store import queries
from service.store.notifications import NotificationsLost, notifications

log = logging.getLogger("fastadapt.feed")
_MANY = 500  # above this many users changed at once, reload every current embedding


def pruner(sessions: sessionmaker[Session], settings):
    """The store's housekeeping (queries.prune) with the settings' retentions; a failure is logged
    and tried again at the next interval."""

    def prune() -> None:
        try:
            with sessions() as s:
                queries.prune(s, settings.change_retention_s, settings.idempotency_ttl_s, settings.audit_retention_days)
        except Exception as e:  # the store went away: the feed says so; pruning waits
            log.warning("pruning the store failed (%s); trying again later", type(e).__name__)

    return prune


class ChangeFeed:
    def __init__(
        self,
        engine: Engine,
        sessions: sessionmaker[Session],
        runtime: Runtime,
        keys: KeyRing,
        interval_s: float,
        listen_url: str | None = None,
        on_sync: Callable[[], None] = lambda: None,
        on_error: Callable[[], None] = lambda: None,
        on_forget: Callable[[str, int], None] = lambda user_id, version: None,
    ):
        """`listen_url`: a libpq URL to LISTEN on (PostgreSQL); None polls only. `on_sync()` runs
        after every successful read of the feed, `on_error()` after a failed one, `on_forget(user
        id, version)` after the cache forgot a person deleted (live quality's books forget them too)."""
        self.engine, self.sessions, self.runtime, self.keys = engine, sessions, runtime, keys
        self.interval_s = interval_s
        self._conn: Connection | None = None  # the connection the polls use, opened on the first one
        self._last = 0
        self.listen_url, self.on_sync, self.on_error, self.on_forget = listen_url, on_sync, on_error, on_forget
        self.seq = 0
        self.healthy = True  # False while the store cannot be read
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # one catch-up at a time

    def load(self) -> None:
        """Start-up: everything current. The sequence is read first, so a write that commits while
        this loads is applied again by the next catch-up rather than missed."""
        with self.sessions() as s:
            self.seq = queries.last_change(s)
            rows = queries.serving_rows(s, self.runtime.model.version)
            for row in rows:
                self.runtime.remember(row)
            for user_id, version in self.runtime.keep_only({row.user_id for row in rows}):  # the deleted
                self.on_forget(user_id, version)
            self.keys.replace(queries.active_keys(s))

    def catch_up(self) -> int:
        """Apply every change after the last one applied; returns how many. The poll is one small
        query on a connection kept open (tens of µs); only changes the cache has not seen yet load
        rows through the ORM, so a poll holds the interpreter lock only briefly (the 1 kHz stream
        loop, docs/BENCHMARKS.md)."""
        with self._lock:
            changes = self._changes_after(self.seq)
            if not changes:
                return 0
            if any(kind == "pruned" and version > self.seq for kind, _, version in changes):
                log.warning("change feed: changes this process had not read were pruned; reloading everything")
                self.load()
                return len(changes)
            behind = {
                subject
                for kind, subject, version in changes
                if kind == "embedding" and version > self.runtime.version_of(subject)
            }
            for kind, subject, version in changes:
                if kind == "delete":
                    self.runtime.forget(subject, version)
                    self.on_forget(subject, version)
            if len(behind) > _MANY:
                with self.sessions() as s:
                    for row in queries.serving_rows(s, self.runtime.model.version):
                        self.runtime.remember(row)
            elif behind:
                for row in self._read(queries.serving_of, self.runtime.model.version, list(behind)):
                    self.runtime.remember(row)
            if any(kind == "key" for kind, _, _ in changes):
                with self.sessions() as s:
                    self.keys.replace(queries.active_keys(s))
            self.seq = self._last
            return len(changes)

    def _read(self, query, *args) -> list:
        """`query(connection, *args)` on the connection the polls keep open, in a read transaction
        of its own (ended, so the next read sees new commits)."""
        try:
            if self._conn is None:
                self._conn = self.engine.connect()
            rows = query(self._conn, *args)
            self._conn.rollback()
        except Exception:
            if self._conn is not None:
                self._conn.invalidate()
                self._conn = None
            raise
        return rows

    def _changes_after(self, seq: int) -> list[tuple[str, str, int]]:
        """(kind, subject, version: 0 for a change of no version, a key's)."""
        rows = self._read(queries.changes_after, seq)
        if rows:
            self._last = rows[-1][0]
        return [(kind, subject, version or 0) for _, kind, subject, version in rows]

    # The background thread -----------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fastadapt-feed", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5)
        if self._conn is not None:
            self._conn.close()

    def _run(self) -> None:
        if self.listen_url:
            self._listen(self.listen_url)
        else:
            self._poll()

    def _poll(self) -> None:
        backoff = self.interval_s
        while not self._stop.is_set():
            self._wake.wait(backoff)
            self._wake.clear()
            if not self._stop.is_set():
                backoff = self.interval_s if self._safe_catch_up() else min(max(2 * backoff, 0.5), 5.0)

    def _listen(self, url: str) -> None:
        """Read the feed at each notification, and every interval in any case. A dropped
        connection is opened again (with back-off), followed by a catch-up: nothing is missed,
        because the feed, not the notification, says what changed."""
        backoff = self.interval_s
        while not self._stop.is_set():
            try:
                for _ in notifications(url, self.interval_s, self._stop):
                    backoff = self.interval_s
                    self._safe_catch_up()
            except NotificationsLost as e:
                self._unhealthy(e)
                self._stop.wait(backoff)
                backoff = min(max(2 * backoff, 0.5), 5.0)

    def _safe_catch_up(self) -> bool:
        try:
            self.catch_up()
        except Exception as e:  # the store went away: keep serving from memory, retry
            self._unhealthy(e)
            return False
        if not self.healthy:
            log.warning("change feed: the store answers again")
        self.healthy = True
        self.on_sync()
        return True

    def _unhealthy(self, e: Exception) -> None:
        self.on_error()
        if self.healthy:
            log.warning("change feed: cannot read the store (%s); retrying", type(e).__name__)
        self.healthy = False
