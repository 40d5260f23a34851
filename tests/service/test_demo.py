import socket
import threading
import time

import httpx
import uvicorn

from clients.demo import api_key, run
from service.app import create_app
from service.settings import Settings


def test_demo_against_a_real_server_on_loopback(trained, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = Settings(checkpoint=trained, database_url=f"sqlite:///{tmp_path / 'demo.db'}", port=port)
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                if httpx.get(url + "/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        lines = []
        key = api_key(None, tmp_path / "demo.keys.json")  # the key file the first start wrote
        result = run(url, key, seed=7, steps=100, out=lines.append)
    finally:
        server.should_exit = True
        thread.join(10)
    assert result["adapted_mse"] < result["zero_velocity_mse"]
    assert 0 < result["latency_p50_ms"] <= result["latency_p99_ms"]
    assert any("POST /adapt 1000 samples" in line for line in lines)
    assert any("MSE adapted" in line for line in lines)
