"""The change feed's LISTEN on a real PostgreSQL server: a write's NOTIFY wakes the listener long
before its interval, and a server it cannot reach raises NotificationsLost."""

import threading
import time

import psycopg
import pytest

from service.store.notifications import NotificationsLost, notifications
from service.store.queries import CHANNEL


def test_a_notify_wakes_the_listener_before_its_interval(pg_database):
    url, stop = pg_database.replace("+psycopg", ""), threading.Event()
    woken = notifications(url, interval_s=30, stop=stop)
    next(woken)  # connected and listening
    sent = time.monotonic()
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(f"NOTIFY {CHANNEL}")
    next(woken)
    assert time.monotonic() - sent < 5  # the notification, not the 30 s interval
    stop.set()
    assert next(woken, "ended") == "ended"


def test_a_server_it_cannot_reach_raises_notifications_lost():
    with pytest.raises(NotificationsLost):
        next(notifications("postgresql://nobody@127.0.0.1:1/none", interval_s=0.1, stop=threading.Event()))
