"""The database goes away and comes back: /predict keeps answering from memory, writes answer 503
and store nothing, /readyz says why, and everything (the change feed included) recovers without a
restart. On a throwaway PostgreSQL cluster of this test's own (initdb and pg_ctl, another port),
so the other tests keep their server."""

import glob
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import httpx
import pytest

from service.store import queries
from service.store.db import session_factory
from tests.postgres import store_engine
from tests.service.live import free_port
from tests.service.servers import server_processes, until

pytestmark = pytest.mark.full  # real server processes: not in make test-fast


class Cluster:
    def __init__(self):
        bins = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
        if not bins and not shutil.which("pg_ctl"):
            reason = "initdb/pg_ctl not installed (Debian: apt-get install postgresql)"
            if os.environ.get("CI") == "true":
                pytest.fail(reason)
            pytest.skip(reason)
        self.bin = Path(bins[-1]).parent if bins else Path(shutil.which("pg_ctl")).parent
        self.dir = Path(tempfile.mkdtemp(prefix="fastadapt-pg-"))
        os.chmod(self.dir, 0o755)
        self.data, self.port = self.dir / "data", free_port()
        self.as_owner = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_owner:
            shutil.chown(self.dir, "postgres")
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "postgres", "--no-sync")
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, tool, *args):
        subprocess.run([*self.as_owner, str(self.bin / tool), *args], check=True, capture_output=True, cwd="/")

    def start(self):
        opts = f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._run("pg_ctl", "-D", str(self.data), "-o", opts, "-l", str(self.dir / "log"), "-w", "start")

    def stop(self):
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")

    def remove(self):
        subprocess.run(
            [*self.as_owner, str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop"],
            capture_output=True,
            cwd="/",
        )
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def cluster():
    c = Cluster()
    c.start()
    yield c
    c.remove()


def test_the_service_rides_out_a_database_outage(cluster, trained, tmp_path, support):
    row = {k: support[k][0] for k in ("state", "robot", "human")}
    with server_processes(1, cluster.url, trained, tmp_path / "keys.json", sync_interval_s=0.1) as (urls, keys, _):
        c = httpx.Client(base_url=urls[0], headers={"Authorization": f"Bearer {keys['operator']}"}, timeout=30)
        assert c.post("/adapt", json={"user_id": "p", "support": support}).status_code == 200

        cluster.stop()
        for _ in range(20):
            assert c.post("/predict", json={"user_id": "p", **row}).status_code == 200
        r = c.post("/adapt", json={"user_id": "q", "support": support})
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable"
        assert c.delete("/users/p").status_code == 503
        assert until(lambda: c.get("/readyz").status_code == 503, timeout=10) < 10
        reason = c.get("/readyz").json()["reason"]
        assert reason == "the database does not answer"  # not a schema "at nothing"
        assert "127.0.0.1" not in reason and "postgres" not in reason

        cluster.start()
        assert until(lambda: c.get("/readyz").status_code == 200, timeout=30) < 30
        r = c.post("/adapt", json={"user_id": "q", "support": support})
        assert r.status_code == 200 and r.json()["version"] == 1  # the refused write left nothing behind
        assert c.post("/predict", json={"user_id": "p", **row}).status_code == 200  # p was never deleted
        # The change feed is back too: a key made by another process is accepted within the bound.
        with store_engine(cluster.url) as engine, session_factory(engine, write=True)() as s:
            new = queries.create_key(s, "after-outage", "robot", "test")
        robot = {"Authorization": f"Bearer {new}"}
        assert until(lambda: c.post("/predict", json={"user_id": "p", **row}, headers=robot).status_code == 200) < 5
        c.close()
