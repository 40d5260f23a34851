"""The README's shell block, run as written against a real server (the shipped model, a SQLite
file): only the address and the key file's path are this test's."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from tests.service.data import support_of
from tests.service.live import live_server

ROOT = Path(__file__).parent.parent


def _shell_blocks(text: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, flags=re.S)


@pytest.mark.full
def test_the_readmes_requests_answer_as_it_says(tmp_path, small_dataset):
    block = next(b for b in _shell_blocks((ROOT / "README.md").read_text()) if "curl" in b)
    (tmp_path / "support.json").write_text(json.dumps({"user_id": "alice", "support": support_of(small_dataset, 2)}))
    with live_server(database_url=f"sqlite:///{tmp_path / 'fastadapt.db'}") as (url, _):
        script = block.replace("localhost:8000", url.removeprefix("http://"))
        run = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    answers = [json.loads(line) for line in run.stdout.replace("}{", "}\n{").splitlines() if line.strip()]
    assert not [a for a in answers if "error" in a], answers
    adapted, predicted, forecast = answers[0], answers[1], answers[2]
    assert adapted["user_id"] == "alice" and adapted["version"] == 1 and len(adapted["embedding"]) == 32
    assert len(predicted["next_human"]) == 2 and predicted["embedding_version"] == 1
    assert len(forecast["positions"]) == len(forecast["velocities"]) == 3
    assert forecast["positions"][0] == pytest.approx(predicted["next_human"], abs=1e-6)  # step 0 is /predict's
    ready, metadata, inferred = answers[3:6]  # the Open Inference Protocol
    assert ready == {"ready": True} and metadata["outputs"][0]["name"] == "next_human"
    assert inferred["outputs"][0]["data"] == pytest.approx(predicted["next_human"], abs=1e-6)
    assert answers[6]["total"] == 1 and answers[7]["user_id"] == "alice"
    assert "embedding_dim" in answers[-2] and answers[-1]["events"][0]["action"] == "delete"
