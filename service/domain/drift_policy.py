"""What live quality does when a person's drift test signals (service/domain/quality.py): count it,
log it, audit it where this process writes (not on the predict plane) and, with
FASTADAPT_AUTO_READAPT, re-adapt the person from their allowed live rows (service/domain/users.py
`Readapting`, the route's use case): one attempt at a time, and at most one version per person per
FASTADAPT_AUTO_READAPT_INTERVAL_S."""

import asyncio
import logging
import math
import time

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service import metrics
from service.domain.quality import LiveQuality, record_drift
from service.domain.users import Readapting
from service.errors import ServiceError
from service.settings import Settings
from service.store.keys import AUTOMATIC
from service.values import Caller

log = logging.getLogger("fastadapt")
AUTO_READAPT = Caller(AUTOMATIC, "operator")  # who the audit trail says made an automatic re-adaptation


class DriftPolicy:
    """The callbacks live quality is built with (`on_drift`, `on_scored`)."""

    def __init__(self, readapting: Readapting, write_sessions: sessionmaker[Session], settings: Settings):
        self.readapting, self.write_sessions, self.settings = readapting, write_sessions, settings
        self.writes = settings.plane != "predict"
        self.loop = asyncio.get_running_loop()
        self._last_auto: dict[str, float] = {}  # person → when an automatic re-adaptation last made a version
        self._trying: set[str] = set()  # people whose attempt runs now

    def on_scored(self, rows: int, ratio: float | None) -> None:
        metrics.LIVE_ROWS.inc(rows)
        if ratio is not None:
            metrics.LIVE_RATIO.observe(ratio)

    def on_drift(self, books: LiveQuality, user_id: str, event: str, report: dict) -> None:
        """`books`: the live quality that saw the drift, whose rows a re-adaptation takes."""
        metrics.DRIFT_EVENTS.labels(event).inc()
        log.warning(
            "%s %s drift: live MSE %.3g, support MSE %.3g", user_id, event, report["live_mse"], report["support_mse"]
        )
        if not self.writes:
            return
        self.loop.run_in_executor(None, record_drift, self.write_sessions, user_id, event, report)
        now = time.monotonic()
        if event == "entered" and self.settings.auto_readapt and user_id not in self._trying:
            if now - self._last_auto.get(user_id, -math.inf) >= self.settings.auto_readapt_interval_s:
                self._trying.add(user_id)
                self.loop.create_task(self.auto_readapt(books, user_id))

    async def auto_readapt(self, books: LiveQuality, user_id: str) -> None:
        """One attempt; only one that made a version spends the person's interval (a refused or
        failed one leaves the next drift free to try)."""
        try:
            new = await self.readapting(user_id, AUTO_READAPT, live_from=books)
        except (ServiceError, SQLAlchemyError) as e:
            log.warning("could not re-adapt %s from live rows: %s", user_id, e)
            return
        finally:
            self._trying.discard(user_id)
        self._last_auto[user_id] = time.monotonic()
        log.warning("re-adapted %s from %d live rows: version %d", user_id, new.n_support, new.version)
