"""A real server on loopback (uvicorn in a thread of the test process), for tests over HTTP."""

import json
import socket
import threading
import time
from contextlib import contextmanager

import httpx
import uvicorn

from service.app import create_app
from service.settings import Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Live-quality settings for tests whose rows come faster than a robot's: slices of 0.05 s and a
# 0.5 s learning time, so a person's level is learned and a change found within a second or two.
FAST_DRIFT = {
    "quality_span_s": 1,
    "quality_min_rows": 50,
    "drift_slice_s": 0.05,
    "drift_learn_s": 0.5,
    "drift_k": 1.0,
    "drift_h": 10.0,
}


@contextmanager
def live_server(log_level: str = "warning", port: int | None = None, **settings):
    """Yields (url, keys) of a running server (on `port`, or a free one); `keys` are the first
    start's, by role."""
    port = port or free_port()
    # Adapts and forecasts in the server's threads unless a test asks for their processes: seconds of
    # start-up each (torch), and a server stopped while its spare starts waits for it. The modules
    # that take the `adapt_processes` fixture run both; tests/service/test_recovery.py runs the spare.
    defaults = {"adapt_processes": 0, "forecast_processes": 0, "adapt_spare": False}
    s = Settings(port=port, **{**defaults, **settings})
    server = uvicorn.Server(
        uvicorn.Config(create_app(s), host="127.0.0.1", port=port, log_level=log_level, log_config=None)
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120  # a ceiling, for a slow machine
        while time.monotonic() < deadline:
            try:
                if httpx.get(url + "/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.05)
        path = s.resolved_key_file()
        yield url, json.loads(path.read_text()) if path.exists() else {}
    finally:
        server.should_exit = True
        thread.join(120)  # a ceiling: the server stops at once on a quiet machine
