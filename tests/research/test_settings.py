"""One source of settings: `train` uses exactly config_for's, flags override only what they name."""

import json
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from fastadapt import main
from models.normalization import Normalizer
from research.cli import SETTING_FLAGS
from research.data import save_npz
from research.methods import METHODS, config_for, make
from research.methods.config import OVERRIDES, MethodConfig
from research.sampling import UserBatches

ROOT = Path(__file__).parent.parent.parent


@pytest.fixture(scope="module")
def data_path(small_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("settings") / "d.npz"
    save_npz(small_dataset, path)
    return path


def _train(data_path, tmp_path, method, *flags):
    out = tmp_path / method
    args = ["train", "--data", str(data_path), "--method", method, "--steps", "2", "--out", str(out), *flags]
    assert main(args) == 0
    return json.loads(out.with_suffix(".json").read_text())


@pytest.mark.parametrize("method", sorted(METHODS))
def test_train_uses_exactly_the_settings_of_the_one_source(method, data_path, tmp_path, small_dataset):
    doc = _train(data_path, tmp_path, method)
    cfg = config_for(method)
    assert doc["training"]["method_config"] == cfg.to_dict()
    assert doc["adaptation"] == cfg.adapt.to_dict()
    assert doc["normalization"]["target"] == cfg.target
    widths = asdict(cfg.widths)
    if method == "oracle":  # its φ is the true user parameters, as many as the simulator has
        widths.pop("embedding_dim")
    assert {k: doc["net"][k] for k in widths} == widths
    # And the sampler draws the batches that the settings describe.
    m = make(method)
    data = UserBatches(small_dataset, Normalizer.fit(small_dataset))
    m.prepare(data)
    support, query = m.sample(data, small_dataset.users, np.random.default_rng(0))
    pooled = method.startswith("supervised")
    assert tuple(query.xs.shape[:-1]) == ((cfg.n_query,) if pooled else (cfg.k_users, cfg.n_query))


def test_a_flag_overrides_only_what_it_names(data_path, tmp_path):
    doc = _train(data_path, tmp_path, "maml", "--inner-lr", "0.02", "--hidden", "16")
    recorded = MethodConfig.from_dict(doc["training"]["method_config"])
    expected = config_for("maml", inner_lr=0.02, hidden=16)
    assert recorded == expected
    assert recorded.adapt.lr == 0.02 and recorded.train_adapt.lr == 0.003  # the training rate is its own flag
    assert doc["adaptation"]["lr"] == 0.02 and doc["net"]["hidden"] == 16
    assert recorded.k_users == 1 and recorded.n_support == 1000  # MAML: one user's 1,000 samples


def test_the_paper_inner_rates():
    for name in ("maml", "anil"):
        assert config_for(name).train_adapt.lr == 0.003 and config_for(name).adapt.lr == 0.01
    for name in ("maml_mrn", "reptile", "supervised_finetuned"):  # paper: 0.01 in both phases
        assert config_for(name).train_adapt.lr == config_for(name).adapt.lr == 0.01
    for name in ("cavia", "ours", "ours_no_ue_init", "ours_no_bias_reduction"):
        assert config_for(name).train_adapt.lr == config_for(name).adapt.lr == 0.05


def test_every_setting_has_a_flag_and_unknown_settings_are_refused():
    assert set(SETTING_FLAGS) == set(OVERRIDES)
    with pytest.raises(ValueError, match="unknown settings"):
        config_for("ours", lambda_three=1.0)


def test_the_documented_train_command_reproduces_the_shipped_recipe():
    readme = (ROOT / "docs/RESEARCH.md").read_text()
    command = re.search(r"^fastadapt train .*$", readme, re.M).group(0)
    flags = {f[2:].replace("-", "_") for f in re.findall(r"--[a-z-]+", command)}
    assert not flags & set(SETTING_FLAGS), "the documented command must not override the recipe"
    method = re.search(r"--method (\w+)", command).group(1)
    shipped = json.loads((ROOT / "models/checkpoints/default.json").read_text())
    assert shipped["method"] == method
    assert MethodConfig.from_dict(shipped["training"]["method_config"]) == config_for(method)
    assert f"--steps {shipped['training']['steps']}" in command
    val = ",".join(str(u) for u in shipped["training"]["val_users"])
    assert f"--val-users {val}" in command
