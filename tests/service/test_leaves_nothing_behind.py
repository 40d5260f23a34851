"""What a crash, a revocation at the wrong moment and a hostile page could leave behind: nothing
(end to end: real server processes, HTTP and WebSocket, a real SQLite file)."""

import signal
import time

import httpx
import pytest
from websockets.sync.client import connect

from service.domain.access import KeyRing
from service.errors import Unauthorized
from service.store.keys import key_hash
from service.values import Caller
from tests.service.live import live_server
from tests.service.servers import alive, descendants, server_processes, until


@pytest.fixture
def store_url(tmp_path):
    """SQLite only: ids are checked before the store is reached."""
    return f"sqlite:///{tmp_path / 'store.db'}"


@pytest.mark.full
def test_a_killed_server_leaves_no_process_behind(trained, tmp_path):
    db = f"sqlite:///{tmp_path / 'k.db'}"
    spare = {"adapt_processes": 1, "adapt_spare": True}
    with server_processes(1, db, trained, tmp_path / "keys.json", **spare) as (_, _, procs):
        server = procs[0]
        children = descendants(server.pid)
        assert children, "the server runs its adapt process"
        server.send_signal(signal.SIGKILL)  # as the OOM killer would
        server.wait(10)
        until(lambda: not any(alive(c) for c in children), timeout=10)


def test_a_key_revoked_during_a_lookup_is_refused_from_then_on():
    ring = KeyRing()
    key = "fa_secret"
    header = [(b"authorization", f"Bearer {key}".encode())]

    class RevokedWhileRead(dict):
        """The old table: while its lookup runs, the feed installs the table without the key."""

        def get(self, k, default=None):
            found = super().get(k, default)
            ring.replace({})
            return found

    ring.replace(RevokedWhileRead({key_hash(key): Caller("robot-1", "robot")}))
    assert ring.caller(header).name == "robot-1"  # the lookup that was already under way
    with pytest.raises(Unauthorized):
        ring.caller(header)  # the memo of the new table never saw the key


@pytest.fixture(scope="module")
def live(trained, tmp_path_factory, adapt_processes):
    """One server for the module's tests (each has its own people)."""
    db = f"sqlite:///{tmp_path_factory.mktemp('leftovers') / 's.db'}"
    settings = {"stream_origins": ["https://cell.example"], "adapt_processes": adapt_processes}
    with live_server(log_level="info", checkpoint=trained, database_url=db, **settings) as (url, keys):
        yield url, keys


def test_no_key_of_a_query_string_reaches_a_log_line(live, caplog, support):
    url, keys = live
    op = {"Authorization": f"Bearer {keys['operator']}"}
    assert httpx.post(url + "/adapt", json={"user_id": "q", "support": support}, headers=op).status_code == 200
    secret = keys["robot"]
    ws_url = url.replace("http", "ws") + f"/predict/stream?user_id=q&key={secret}"
    with caplog.at_level("INFO"):
        with connect(ws_url, additional_headers={"Authorization": f"Bearer {secret}"}):
            pass
        time.sleep(0.2)
    assert "WebSocket" in caplog.text  # the upgrade was logged
    assert secret not in caplog.text and "key=" not in caplog.text


def test_stream_upgrades_from_a_foreign_origin_are_refused(live, support):
    url, keys = live
    op = {"Authorization": f"Bearer {keys['operator']}"}
    assert httpx.post(url + "/adapt", json={"user_id": "o", "support": support}, headers=op).status_code == 200
    ws_url = url.replace("http", "ws") + "/predict/stream?user_id=o"
    robot = {"Authorization": f"Bearer {keys['robot']}"}
    with pytest.raises(Exception) as e:
        connect(ws_url, additional_headers={**robot, "Origin": "https://evil.example"})
    assert "403" in str(e.value)
    with connect(ws_url, additional_headers={**robot, "Origin": "https://cell.example"}):
        pass  # an allowed page
    with connect(ws_url, additional_headers=robot):
        pass  # no Origin at all, as a robot's client sends


def test_the_dashboard_page_and_its_files_forbid_framing_and_sniffing(live):
    url, _ = live
    for path in ("/dashboard", "/dashboard/static/app.js", "/dashboard/static/style.css"):
        r = httpx.get(url + path)
        assert r.status_code == 200, path
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in csp and "script-src 'self'" in csp, path
        assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff"


@pytest.mark.parametrize("user_id", [".", "..", "...", "....."])
def test_ids_made_only_of_dots_are_refused(client, support, user_id):
    r = client.post("/adapt", json={"user_id": user_id, "support": support})
    assert r.status_code == 422 and r.json()["field"] == "user_id"
    assert client.post("/adapt", json={"user_id": f"{user_id}a", "support": support}).status_code == 200
    assert client.get("/users").json()["total"] == 1


@pytest.mark.full
def test_the_workers_die_with_a_server_whose_children_are_listed(trained, tmp_path):
    """The same through `--workers 2`: uvicorn's supervisor, its workers and their adapt processes."""
    db = f"sqlite:///{tmp_path / 'w.db'}"
    with server_processes(1, db, trained, tmp_path / "keys.json", workers=2, adapt_processes=1) as (_, _, procs):
        supervisor = procs[0]
        tree = descendants(supervisor.pid)
        assert len(tree) >= 4, tree  # two workers, an adapt process each (and resource trackers)
        supervisor.send_signal(signal.SIGKILL)
        supervisor.wait(10)
        until(lambda: not any(alive(c) for c in tree), timeout=15)
