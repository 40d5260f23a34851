"""Several server processes on one store (SQLite file, PostgreSQL): they agree within the bound."""

import threading

import httpx
import pytest

from tests.postgres import store_url_of
from tests.service.servers import server_processes, until

pytestmark = pytest.mark.full  # real server processes: not in make test-fast

BOUND_S = 2.0  # generous against the 0.1 s interval used here: CI machines stall


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def two(request, trained, tmp_path_factory):
    """Two server processes on one store, shared by the tests of this module (each its own people)."""
    tmp = tmp_path_factory.mktemp("replicas")
    store_url = store_url_of(request, tmp)
    with server_processes(2, store_url, trained, tmp / "keys.json", sync_interval_s=0.1) as (urls, keys, _):
        auth = {"Authorization": f"Bearer {keys['operator']}"}
        a, b = (httpx.Client(base_url=u, headers=auth, timeout=30) for u in urls)
        yield a, b
        a.close()
        b.close()


def _row(support, i=0):
    return {k: support[k][i] for k in ("state", "robot", "human")}


def test_an_adapt_on_one_is_served_by_the_other_and_a_delete_refused(two, support):
    a, b = two
    assert a.post("/adapt", json={"user_id": "p", "support": support}).status_code == 200
    predict = lambda: b.post("/predict", json={"user_id": "p", **_row(support)})  # noqa: E731
    assert until(lambda: predict().status_code == 200) < BOUND_S
    assert a.post("/adapt", json={"user_id": "p", "support": support}).json()["version"] == 2
    assert until(lambda: predict().json()["embedding_version"] == 2) < BOUND_S
    assert a.delete("/users/p").status_code == 204
    assert until(lambda: predict().status_code == 404) < BOUND_S
    assert b.get("/users/p").status_code == 404
    # Registered again: versions go on (3), and the other process serves the new one.
    assert a.post("/adapt", json={"user_id": "p", "support": support}).json()["version"] == 3
    assert until(lambda: predict().status_code == 200 and predict().json()["embedding_version"] == 3) < BOUND_S


def test_concurrent_adapts_through_both_give_consecutive_versions_and_the_highest_wins(two, support):
    a, b = two
    versions, lock = [], threading.Lock()

    def adapt(client):
        for _ in range(4):
            r = client.post("/adapt", json={"user_id": "race", "support": support})
            assert r.status_code == 200, r.text
            with lock:
                versions.append(r.json()["version"])

    threads = [threading.Thread(target=adapt, args=(c,)) for c in (a, b, a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(versions) == list(range(1, 17))
    for c in (a, b):
        assert (
            until(
                lambda c=c: (
                    c.post("/predict", json={"user_id": "race", **_row(support)}).json().get("embedding_version") == 16
                )
            )
            < BOUND_S
        )
    assert a.get("/users/race/embeddings").json()["total"] == 16


def test_workers_on_one_port_agree(store_url, trained, tmp_path, support):
    with server_processes(1, store_url, trained, tmp_path / "keys.json", workers=2, sync_interval_s=0.1) as (
        urls,
        keys,
        _,
    ):
        auth = {"Authorization": f"Bearer {keys['operator']}"}
        with httpx.Client(base_url=urls[0], headers=auth) as c:
            assert c.post("/adapt", json={"user_id": "w", "support": support}).status_code == 200
            assert c.post("/adapt", json={"user_id": "w", "support": support}).json()["version"] == 2

        def every_connection_sees(version: int) -> bool:
            # New connections land on either worker; 20 of them reach both with near certainty.
            for _ in range(20):
                with httpx.Client(base_url=urls[0], headers=auth) as fresh:
                    r = fresh.post("/predict", json={"user_id": "w", **_row(support)})
                    if r.status_code != 200 or r.json()["embedding_version"] != version:
                        return False
            return True

        assert until(lambda: every_connection_sees(2), timeout=10, every=0.05) < 10
