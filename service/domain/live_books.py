"""Live quality across processes. Each process scores only the streams it answers; so that the
control plane's dashboard sees what the predict planes scored, every process with a book
publishes a bounded summary of it (its first `people` reports: those in drift, then the most
recently scored) every `interval_s`, from the change feed's thread and never from the serving
thread. The quality routes of any process merge the fresh summaries of the others with their own
book, so a stream shows everywhere within `interval_s` plus the feed's sync (docs/OPERATIONS.md,
"Live quality")."""

import logging
import os
import socket
import time

from sqlalchemy.exc import SQLAlchemyError

from service.domain.quality import LiveQuality
from service.store import queries

log = logging.getLogger("fastadapt.quality")


class Books:
    def __init__(
        self, quality: LiveQuality, read_sessions, write_sessions, plane: str, interval_s: float, most: int
    ):  # most: the users a summary holds
        self.quality, self.read_sessions, self.write_sessions = quality, read_sessions, write_sessions
        self.plane, self.interval_s, self.most = plane, interval_s, most
        self.host, self.pid = socket.gethostname(), os.getpid()
        self.process = f"{self.host}:{self.pid}:{time.time_ns()}"  # a restarted pid is another process
        self._last = -float("inf")
        self._said = False  # whether the store holds a non-empty summary of ours
        self._warned = False

    def publish(self) -> None:
        """The summary, at most once per interval (the feed's thread calls it after every sync)."""
        now = time.monotonic()
        if self.interval_s <= 0 or now - self._last < self.interval_s:
            return
        self._last = now
        rows, _ = self.quality.page(0, self.most)
        if not rows and not self._said:
            return
        where = {"pid": self.pid, "plane": self.plane, "host": self.host}
        try:
            with self.write_sessions() as s:
                queries.publish_book(s, self.process, self.plane, [{**r, "process": where} for r in rows])
            self._said, self._warned = bool(rows), False
        except SQLAlchemyError as e:  # a read-only store, or the store went away: say it once
            if not self._warned:
                log.warning("live quality: could not publish this process's summary (%s)", type(e).__name__)
                self._warned = True

    def _others(self) -> list[dict]:
        """Every fresh report other processes published, each with its process and age."""
        if self.interval_s <= 0:
            return []
        with self.read_sessions() as s:
            books = queries.published_books(s, 3 * self.interval_s + 1)
        now = time.time()
        out = []
        for b in books:
            if b.process == self.process:
                continue
            age = now - b.published_at.timestamp()
            for r in b.people:
                idle = None if r.get("idle_s") is None else r["idle_s"] + age
                out.append({**r, "idle_s": idle, "process": {**r["process"], "age_s": age}})
        return out

    def report(self, user_id: str, own: dict) -> dict:
        """The person's report from the process that scored them most recently (this one's, when no
        other has or when none scored them yet), with how many processes hold a book of them."""
        found = [r for r in self._others() if r["user_id"] == user_id]
        if own["rows_scored"]:
            found.append(own)
        if not found:
            return {**own, "books": 0}
        best = min(found, key=_recency)
        return {**best, "books": len(found)}

    def page(self, offset: int, limit: int, where: dict) -> tuple[list[dict], int]:
        """A page of everyone any process scored: in drift first, then the most recently scored; a
        person in several books is shown from the most recent one. Alone, this process's book pages
        itself; beside others, each process gives its first `people` reports (this one as it would
        publish them), so a page never costs more than the summaries do."""
        others = self._others()
        if not others:
            mine, total = self.quality.page(offset, limit)
            return [{**r, "process": where} for r in mine], total
        mine, total = self.quality.page(0, self.most)
        best: dict[str, dict] = {}
        for r in [{**r, "process": where} for r in mine] + others:
            held = best.get(r["user_id"])
            if held is None or _recency(r) < _recency(held):
                best[r["user_id"]] = r
        merged = sorted(best.values(), key=lambda r: (r["drift"]["state"] != "drift", _recency(r)))
        extra = len({r["user_id"] for r in others} - {r["user_id"] for r in mine})
        return merged[offset : offset + limit], total + extra


def _recency(report: dict) -> tuple:
    idle = report.get("idle_s")
    return (idle if idle is not None else float("inf"), -report["rows_in_span"])
