import json
import re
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


def test_every_post_documents_its_body_and_answer():
    spec = json.loads((ROOT / "openapi.json").read_text())
    for path in ("/adapt", "/predict", "/predict/batch"):
        post = spec["paths"][path]["post"]
        body = post["requestBody"]["content"]["application/json"]["schema"]
        if "$ref" in body:
            body = spec["components"]["schemas"][body["$ref"].rsplit("/", 1)[1]]
        assert {"user_id"} <= set(body["required"]), path
        assert "schema" in post["responses"]["200"]["content"]["application/json"], path


def test_every_reference_in_the_document_resolves():
    spec = json.loads((ROOT / "openapi.json").read_text())
    refs = re.findall(r'"\$ref": "([^"]+)"', json.dumps(spec))
    assert refs
    for ref in refs:
        assert ref.startswith("#/components/schemas/") and ref.rsplit("/", 1)[1] in spec["components"]["schemas"], ref


def test_asyncapi_json_matches_the_stream_route(tmp_path):
    out = tmp_path / "asyncapi.json"
    assert main(["asyncapi", "--out", str(out)]) == 0
    committed = json.loads((ROOT / "asyncapi.json").read_text())
    assert json.loads(out.read_text()) == committed, "asyncapi.json drifted: run `fastadapt asyncapi`"
    messages = committed["components"]["messages"]
    assert {"rowJson", "rowBinary", "answerJson", "answerBinary", "error"} <= set(messages)
    assert set(committed["x-close-codes"]) >= {"4404", "4409", "4408"}


def test_the_api_table_lists_every_route():
    spec = json.loads((ROOT / "openapi.json").read_text())
    routes = {f"{m.upper()} {p.replace('{user_id}', '{id}')}" for p, ops in spec["paths"].items() for m in ops}
    readme = (ROOT / "docs/OPERATIONS.md").read_text()
    table = readme.split("## API", 1)[1].split("\n\n", 2)[1]
    listed = set(re.findall(r"`((?:GET|POST|DELETE|PUT|PATCH) /[^`]*)`", table))
    assert routes <= listed, f"missing from the API table of docs/OPERATIONS.md: {sorted(routes - listed)}"
