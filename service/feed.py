"""Keeps a process's memory (embeddings, keys) in step with the store, whoever wrote to it.

Every write appends to the `changes` table in its own transaction. A background thread reads the
changes after the last one it applied: on SQLite every `sync_interval_s`; on PostgreSQL as soon
as a NOTIFY arrives, with the same read every `sync_interval_s` as the backstop for a dropped
notification connection. So a change reaches every process within about one interval on SQLite
and within milliseconds on PostgreSQL (docs/BENCHMARKS.md measures both).
"""

import logging
import threading

from sqlalchemy.orm import Session, sessionmaker

from service import store
from service.access import KeyRing
from service.runtime import Runtime

log = logging.getLogger("fastadapt.feed")
CHANNEL = "fastadapt_changes"
_MANY = 500  # above this many users changed at once, reload every current embedding


class ChangeFeed:
    def __init__(self, sessions: sessionmaker[Session], runtime: Runtime, keys: KeyRing, interval_s: float):
        self.sessions, self.runtime, self.keys, self.interval_s = sessions, runtime, keys, interval_s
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
            self.seq = store.last_change(s)
            for row in store.all_current(s):
                self.runtime.remember(row)
            self.keys.replace(store.active_keys(s))

    def catch_up(self) -> int:
        """Apply every change after the last one applied; returns how many."""
        with self._lock, self.sessions() as s:
            changes = store.changes_after(s, self.seq)
            if not changes:
                return 0
            changed = {c.subject for c in changes if c.kind == "embedding"}
            rows = store.all_current(s, None if len(changed) > _MANY else list(changed))
            for c in changes:
                if c.kind == "delete":
                    self.runtime.forget(c.subject, c.version)
            for row in rows:
                self.runtime.remember(row)
            if any(c.kind == "key" for c in changes):
                self.keys.replace(store.active_keys(s))
            self.seq = changes[-1].seq
            return len(changes)

    # The background thread -----------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fastadapt-feed", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5)

    def notify(self) -> None:
        """Wake the thread now (a NOTIFY arrived)."""
        self._wake.set()

    def _run(self) -> None:
        backoff = self.interval_s
        while not self._stop.is_set():
            self._wake.wait(backoff)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.catch_up()
                if not self.healthy:
                    log.warning("change feed: the store answers again")
                self.healthy, backoff = True, self.interval_s
            except Exception as e:  # the store went away: keep serving from memory, retry slower
                if self.healthy:
                    log.warning("change feed: cannot read the store (%s); retrying", type(e).__name__)
                self.healthy, backoff = False, min(max(backoff * 2, self.interval_s), 5.0)
