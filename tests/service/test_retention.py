"""A year of writes: the change feed, the idempotent answers and the audit trail are pruned as
documented, and a process that falls behind a prune reloads and converges."""

import time

import pytest
from sqlalchemy import func, select

from service.store.db import session_factory
from service.store.orm import AuditEvent, Change
from tests.postgres import store_engine
from tests.service.servers import until


def _count(url: str, table) -> int:
    with store_engine(url) as engine, session_factory(engine)() as s:
        return s.scalar(select(func.count()).select_from(table))


def _row(support, i=0):
    return {k: support[k][i] for k in ("state", "robot", "human")}


@pytest.mark.full
def test_changes_are_pruned_and_a_process_behind_the_prune_reloads(make_client, store_url, support):
    fast = make_client(change_retention_s=0.5, prune_interval_s=0.2)
    slow = make_client(sync_interval_s=3.0, prune_interval_s=60)  # reads the feed rarely
    for i in range(20):
        assert fast.post("/adapt", json={"user_id": f"p{i}", "support": support}).status_code == 200
    assert fast.delete("/users/p0").status_code == 204
    # The fast process prunes what is older than half a second, so the table stays small...
    until(lambda: _count(store_url, Change) <= 3)
    # ...and the slow one, whose last change read is gone, reloads everything instead of missing it.
    until(lambda: slow.post("/predict", json={"user_id": "p19", **_row(support)}).status_code == 200)
    assert slow.post("/predict", json={"user_id": "p0", **_row(support)}).status_code == 404


def test_an_old_idempotency_key_never_replays_a_deleted_version(client, support):
    key = {"Idempotency-Key": "reg-d-1"}
    first = client.post("/adapt", json={"user_id": "d", "support": support}, headers=key)
    assert first.status_code == 200 and first.json()["version"] == 1
    again = client.post("/adapt", json={"user_id": "d", "support": support}, headers=key)
    assert again.json() == first.json()  # a retry while the version exists gets its answer
    assert client.delete("/users/d").status_code == 204
    retry = client.post("/adapt", json={"user_id": "d", "support": support}, headers=key)
    assert retry.status_code == 200 and retry.json()["version"] == 2  # a new version, as GET shows
    assert client.get("/users/d").json()["current_version"] == 2


def test_idempotent_answers_expire_and_the_audit_trail_keeps_what_its_setting_says(make_client, store_url, support):
    client = make_client(idempotency_ttl_s=0.5, audit_retention_days=0, prune_interval_s=0.2)
    key = {"Idempotency-Key": "reg-e-1"}
    assert client.post("/adapt", json={"user_id": "e", "support": support}, headers=key).json()["version"] == 1
    time.sleep(0.6)
    r = client.post("/adapt", json={"user_id": "e", "support": support}, headers=key)
    assert r.json()["version"] == 2  # expired: processed as a new request
    until(lambda: _count(store_url, AuditEvent) == 0)  # 0 days: nothing kept


def test_the_audit_trail_is_kept_by_default(make_client, store_url, support):
    client = make_client(prune_interval_s=0.2)
    assert client.post("/adapt", json={"user_id": "k", "support": support}).status_code == 200
    time.sleep(0.5)
    assert _count(store_url, AuditEvent) >= 1
