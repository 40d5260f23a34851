"""The change feed's notifications on PostgreSQL: LISTEN on the channel every write notifies
(queries.CHANNEL), so a process reads the feed as soon as another one has written."""

import threading
from collections.abc import Iterator

from service.store.queries import CHANNEL


class NotificationsLost(Exception):
    """The LISTEN connection could not be opened or was dropped."""


def notifications(url: str, interval_s: float, stop: threading.Event) -> Iterator[None]:
    """Yields once connected, then after each NOTIFY and after every `interval_s` without one, until
    `stop` is set. A failed or dropped connection raises NotificationsLost."""
    import psycopg  # PostgreSQL only: a SQLite deployment never imports it

    try:
        with psycopg.connect(url, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f"LISTEN {CHANNEL}")
            yield
            while not stop.is_set():
                for _ in conn.notifies(timeout=interval_s, stop_after=1):
                    pass
                yield
    except psycopg.Error as e:
        raise NotificationsLost(str(e)) from e
