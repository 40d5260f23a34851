"""`fastadapt export`: Reptile's training saved as reptile_bias serves that method's adaptation."""

import json

from fastadapt import main
from models.api import Model
from research.methods import make
from research.methods.config import BIAS_LR
from research.training import train


def test_reptiles_training_exported_as_reptile_bias(small_dataset, tmp_path, capsys):
    stem = tmp_path / "reptile"
    version = train(small_dataset.of_users([0, 1]), make("reptile", hidden=16), 5, out=stem, progress=False)[3]
    assert main(["export", "--checkpoint", str(stem), "--method", "ours", "--out", str(tmp_path / "x")]) == 2
    assert "not reptile's" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
    assert not main(["export", "--checkpoint", str(stem), "--method", "reptile_bias", "--out", str(tmp_path / "rb")])
    doc = json.loads((tmp_path / "rb.json").read_text())
    assert doc["model_version"] == version and doc["method"] == "reptile_bias"
    assert doc["adaptation"]["lr"] == BIAS_LR == doc["training"]["method_config"]["adapt"]["lr"]
    assert doc["exported_from"]["method"] == "reptile"
    assert Model(tmp_path / "rb").personal == "bias"
