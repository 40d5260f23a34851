import json
import shutil

import numpy as np
import pytest
import torch

from models import checkpoint
from models.checkpoint import CheckpointError


def _copy(stem, tmp_path):
    for suffix in (".safetensors", ".json"):
        shutil.copy(stem.with_suffix(suffix), tmp_path / f"c{suffix}")
    return tmp_path / "c"


def test_checkpoint_round_trips_exactly(trained, tmp_path):
    net, norm, adapt, doc = checkpoint.load(trained)
    stem = tmp_path / "again"
    version = checkpoint.save(stem, net, norm, adapt, doc["method"], {"training": doc["training"]})
    assert version == doc["model_version"]  # same weights, same digest
    net2, norm2, adapt2, doc2 = checkpoint.load(stem)
    for (k, a), (_, b) in zip(net.state_dict().items(), net2.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    assert norm2.to_dict() == norm.to_dict() and adapt2 == adapt
    assert doc2["net"] == doc["net"] and doc2["training"]["steps"] == 300


def test_json_records_how_the_model_was_made(trained):
    doc = json.loads(trained.with_suffix(".json").read_text())
    assert doc["method"] == "ours" and doc["net"]["embedding_dim"] == 32
    assert doc["normalization"]["target"] == "residual"
    assert {"steps", "seed", "code_revision", "train_users", "val_users"} <= set(doc["training"])
    assert len(doc["model_version"]) == 16


def test_truncated_weights_are_refused(trained, tmp_path):
    stem = _copy(trained, tmp_path)
    w = stem.with_suffix(".safetensors")
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="corrupted, truncated"):
        checkpoint.load(stem)


def test_flipped_byte_is_refused(trained, tmp_path):
    stem = _copy(trained, tmp_path)
    w = stem.with_suffix(".safetensors")
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match"):
        checkpoint.load(stem)


def test_weights_that_do_not_fit_the_description_are_refused(trained, tmp_path):
    stem = _copy(trained, tmp_path)
    meta = stem.with_suffix(".json")
    doc = json.loads(meta.read_text())
    doc["net"]["hidden"] = 99
    meta.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="does not match the network"):
        checkpoint.load(stem)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        checkpoint.load(tmp_path / "nothing")


def test_a_pickle_is_never_loaded(trained, tmp_path):
    stem = _copy(trained, tmp_path)
    w = stem.with_suffix(".safetensors")
    torch.save({"x": torch.zeros(3)}, w)  # a pickle under the right name
    doc = json.loads(stem.with_suffix(".json").read_text())
    doc["weights_sha256"] = checkpoint.digest(w)  # even with a matching digest
    stem.with_suffix(".json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError):
        checkpoint.load(stem)


def test_short_training_beats_zero_velocity(trained):
    doc = json.loads(trained.with_suffix(".json").read_text())
    last = doc["training"]["validation_log"][-1]
    assert last["val_adapted_mse"] < last["val_zero_velocity_mse"] / 5
    assert np.isfinite(last["val_population_mse"])


def test_a_checkpoint_written_before_the_rename_is_read_under_the_new_names(trained, tmp_path):
    stem = _copy(trained, tmp_path)
    meta = stem.with_suffix(".json")
    doc = json.loads(meta.read_text())
    doc["net"]["history"] = doc["net"].pop("window")
    doc["training"]["method_config"]["widths"]["history"] = doc["training"]["method_config"]["widths"].pop("window")
    doc["method"] = "ours_history"
    meta.write_text(json.dumps(doc))
    net, _, _, read = checkpoint.load(stem)
    assert net.config.window == 1 and read["method"] == "ours_window"
    assert "history" not in read["training"]["method_config"]["widths"]


def test_the_renamed_shipped_stem_is_found_under_its_old_name_with_a_warning():
    from models.files import SHIPPED, SHIPPED_OURS_WINDOW, paths

    with pytest.warns(FutureWarning, match="ours_window"):
        assert paths(SHIPPED.with_name("history")) == paths(SHIPPED_OURS_WINDOW)
