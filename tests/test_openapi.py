import json
from pathlib import Path

from fastadapt import main

ROOT = Path(__file__).parent.parent


def test_openapi_json_matches_the_app(tmp_path):
    out = tmp_path / "openapi.json"
    assert main(["openapi", "--out", str(out)]) == 0
    committed = json.loads((ROOT / "openapi.json").read_text())
    assert json.loads(out.read_text()) == committed, "openapi.json drifted: run `fastadapt openapi`"
    assert {
        "/adapt",
        "/predict",
        "/predict/batch",
        "/users",
        "/users/{user_id}",
        "/users/{user_id}/embeddings",
        "/model",
        "/healthz",
        "/readyz",
    } <= set(committed["paths"])
