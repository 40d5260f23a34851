import pytest

from models.api import Model
from research.demo import api_key, run
from tests.service.live import live_server

pytestmark = pytest.mark.full  # a whole demo run against a live server: not in make test-fast


def test_demo_against_a_real_server_on_loopback(trained, trained_window, tmp_path):
    db = f"sqlite:///{tmp_path / 'demo.db'}"
    with live_server(checkpoint=trained, window_checkpoint=str(trained_window), database_url=db) as (url, _):
        key = api_key(None, tmp_path / "demo.keys.json")  # the key file the first start wrote
        lines = []
        result = run(url, key, seed=7, steps=100, out=lines.append)
    assert result["adapted_mse"] < result["zero_velocity_mse"]
    assert result["batch_agrees"] and result["stream_agrees"]  # each kind of client, one answer
    assert result["answered_by"] == [Model(trained_window).version]  # the window model answers the fed client
    assert result["adapted_mse"] != result["bare_row_mse"]
    assert 0 < result["http_latency_p50_ms"] <= result["http_latency_p99_ms"]
    assert 0 < result["stream_latency_p50_ms"] <= result["stream_latency_p99_ms"]
    assert any("POST /adapt 1000 samples" in line for line in lines)
    assert any("stream (binary)" in line for line in lines) and any("HTTP batch" in line for line in lines)
