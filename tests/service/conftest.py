import json

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.service.data import support_of


@pytest.fixture
def make_client(trained, tmp_path, store_url):
    """Start the real app (lifespan included) on the store (a SQLite file, a PostgreSQL schema);
    call again to 'restart' it.

    The client sends the operator key of the key file that the first start wrote; `client.keys`
    holds all three (robot, dashboard, operator)."""
    clients = []

    def start(**overrides):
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
