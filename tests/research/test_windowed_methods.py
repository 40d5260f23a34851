import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from fastadapt import main
from models.normalization import Normalizer
from research.data import Dataset, save_npz
from research.methods import PAPER_ROWS, TABLE_I_WINDOW, WINDOW_ROWS, config_for, make, trained_as
from research.methods.config import WINDOW_STEPS
from research.sampling import UserBatches

WINDOWED = [m.name for m in WINDOW_ROWS]


def test_every_row_of_the_paper_has_a_windowed_variant_with_its_own_settings():
    assert WINDOWED == [f"{m.name}_window" for m in PAPER_ROWS]
    for base in PAPER_ROWS:
        cfg = config_for(f"{base.name}_window")
        want = config_for(base.name)
        assert cfg == replace(want, widths=replace(want.widths, window=WINDOW_STEPS))
        assert isinstance(make(f"{base.name}_window"), base)
    assert trained_as("supervised_finetuned_window") == "supervised_fixed_window"
    assert set(WINDOWED) <= set(TABLE_I_WINDOW) and "ours" in TABLE_I_WINDOW


def perturbed(d: Dataset, rows: np.ndarray, rng) -> Dataset:
    """`d` with every input of `rows` replaced by noise (targets of other rows untouched)."""
    arrays = {k: getattr(d, k).copy() for k in ("state", "robot", "human", "next_human", "user", "episode")}
    for k in ("state", "robot", "human"):
        arrays[k][rows] += rng.normal(0, 1, arrays[k][rows].shape).astype(arrays[k].dtype)
    return Dataset(**arrays, meta=d.meta)


@pytest.mark.parametrize("name", WINDOWED)
def test_a_windowed_method_never_reads_past_the_step_or_across_episodes(name, small_dataset):
    """Adapt on rows of one episode, predict rows of another: noise put into every later row of
    those episodes, and into every other episode, changes no prediction; noise in the row before
    the last query row does."""
    d, rng = small_dataset, np.random.default_rng(0)
    user = int(d.users[0])
    qa, sb = (np.flatnonzero((d.user == user) & (d.episode == e)) for e in np.unique(d.episode[d.user == user])[:2])
    query, support = qa[200:260], sb[100:300]
    later = np.r_[qa[qa > query.max()], sb[sb > support.max()]]
    others = np.flatnonzero(~np.isin(np.arange(len(d)), np.r_[qa, sb]))
    method = make(name, hidden=32)
    torch.manual_seed(0)
    net = method.build(method.cfg.widths.net_config(d.dims)).eval()
    norm = Normalizer.fit(d, method.cfg.target)

    def predict(data: Dataset) -> torch.Tensor:
        b = UserBatches(data, norm, method.cfg.widths.window)
        method.prepare(b)
        return method.predict_adapted(net, b.data.index(support), b.data.index(query), user=user).detach()

    clean = predict(d)
    assert torch.equal(predict(perturbed(d, np.r_[later, others], rng)), clean)
    inside = predict(perturbed(d, np.array([query.max() - 1]), rng))
    assert not torch.equal(inside[-1], clean[-1])


@pytest.mark.full
def test_the_window_table_pairs_with_ours_window_and_reports_the_gain_of_adapting(small_dataset, tmp_path):
    save_npz(small_dataset, tmp_path / "d.npz")
    methods = "supervised_fixed_window,supervised_finetuned_window,ours_window,ours"
    args = ["evaluate", "--data", str(tmp_path / "d.npz"), "--config", "test", "--methods", methods]
    assert main([*args, "--paired-with", "ours_window", "--out", str(tmp_path / "run")]) == 0
    result = json.loads((tmp_path / "run" / "results.json").read_text())
    rows = result["rows"]
    assert result["reference"] == "ours_window" and rows["ours_window"]["ratio_to_ours"] == pytest.approx(1.0)

    def cell(m, f):
        return json.loads((tmp_path / "run" / "cells" / f"{m}_f{f}_s0.json").read_text())

    ratios = [cell("ours", f)["mse"] / cell("ours_window", f)["mse"] for f in (0, 1)]
    assert rows["ours"]["ratio_to_ours"] == pytest.approx(np.mean(ratios))
    # The fixed model does not adapt: no gain is claimed for it.
    assert "per_user_unadapted" not in cell("supervised_fixed_window", 0)
    assert "gain_of_adapting" not in rows["supervised_fixed_window"]
    tuned = [cell("supervised_finetuned_window", f) for f in (0, 1)]
    gains = [1 - c["per_user"][u] / c["per_user_unadapted"][u] for c in tuned for u in c["per_user"]]
    assert rows["supervised_finetuned_window"]["gain_of_adapting"] == pytest.approx(np.mean(gains))
    assert rows["supervised_finetuned_window"]["gain_of_adapting_sd"] == pytest.approx(np.std(gains, ddof=1))
    table = (tmp_path / "run" / "table.md").read_text()
    assert "ratio to ours_window" in table and "gain of adapting" in table
    assert main([*args, "--paired-with", "cavia", "--out", str(tmp_path / "other")]) == 2
