import json
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.store.db import make_engine
from service.store.migrate import upgrade_to_head
from tests.service.data import support_of


@pytest.fixture(scope="session")
def migrated_store(tmp_path_factory) -> Path:
    """An empty SQLite store at this code's schema: copied where a test's store does not exist yet,
    rather than migrated again at each start (tests/migrations/ and the first starts of
    tests/service/test_startup.py migrate empty stores)."""
    path = tmp_path_factory.mktemp("migrated") / "store.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade_to_head(engine)
    engine.dispose()
    return path


@pytest.fixture
def make_client(trained, tmp_path, store_url, migrated_store):
    """Start the real app (lifespan included) on the store (a SQLite file, a PostgreSQL schema);
    call again to 'restart' it.

    The client sends the operator key of the key file that the first start wrote; `client.keys`
    holds all three (robot, dashboard, operator)."""
    clients = []
    sqlite_file = Path(store_url.removeprefix("sqlite:///")) if store_url.startswith("sqlite:///") else None

    def start(**overrides):
        if sqlite_file is not None and not sqlite_file.exists():  # a test may have made its own before
            shutil.copy(migrated_store, sqlite_file)
        options = {
            "checkpoint": trained,
            "database_url": store_url,
            "key_file": tmp_path / "store.keys.json",
            "adapt_processes": 0,  # adapts in the app's threads: a process pool per test would cost seconds;
            "forecast_processes": 0,  # forecasts too (tests/service/test_horizon_serving.py runs the process)
            **overrides,  # the pool runs in every test of real server processes and live servers
        }
        settings = Settings(**options)
        client = TestClient(create_app(settings))
        client.__enter__()
        clients.append(client)
        key_file = settings.resolved_key_file()
        client.keys = json.loads(key_file.read_text()) if key_file.exists() else {}
        if "operator" in client.keys:
            client.headers["Authorization"] = f"Bearer {client.keys['operator']}"
        return client

    yield start
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture(scope="module", params=[0, pytest.param(1, marks=pytest.mark.full)], ids=["threads", "process"])
def adapt_processes(request) -> int:
    """Where a module's live server does its adapt work: in its threads (the fast loop) and, in the
    full suite, also in an adapt process (seconds to start: it imports torch)."""
    return request.param


@pytest.fixture
def client(make_client):
    return make_client()


@pytest.fixture
def support(small_dataset):
    return support_of(small_dataset, 5)
