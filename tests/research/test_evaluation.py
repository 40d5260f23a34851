import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fastadapt import main
from models.normalization import Normalizer
from research.data import save_npz
from research.evaluation import folds_of
from research.methods import TABLE_I
from research.sampling import UserBatches
from tests.conftest import kept


def test_folds_partition_the_users_without_overlap():
    users = np.arange(20)
    folds = folds_of(users, 5)
    assert [len(f) for f in folds] == [4] * 5
    assert sorted(np.concatenate(folds).tolist()) == users.tolist()
    for i, test in enumerate(folds):
        train = np.setdiff1d(users, test)
        assert not set(train) & set(test)
        assert all(not set(test) & set(other) for j, other in enumerate(folds) if j != i)


def test_support_and_query_never_share_an_episode(small_dataset):
    data = UserBatches(small_dataset, Normalizer.fit(small_dataset))
    rng = np.random.default_rng(0)
    for user in small_dataset.users:
        for _ in range(5):
            s, q = data.episode_split(user, 1000, 1000, rng)
            assert len(s) == 1000 and len(q) == 1000
            assert np.all(small_dataset.user[s] == user) and np.all(small_dataset.user[q] == user)
            assert not set(small_dataset.episode[s]) & set(small_dataset.episode[q])
            assert len(np.unique(s)) == len(s)


@pytest.fixture(scope="module")
def evaluated(request, small_dataset, tmp_path_factory):
    """`fastadapt evaluate` of every method on the small dataset, kept like a trained fixture (its
    code's digest) and copied here, where the analysis adds to it."""

    def make_it(out: Path) -> None:
        out.mkdir()
        save_npz(small_dataset, out / "d.npz")
        assert main(["evaluate", "--data", str(out / "d.npz"), "--config", "test", "--out", str(out / "run")]) == 0

    out = tmp_path_factory.mktemp("eval") / "evaluated"
    shutil.copytree(kept(request, "evaluated", make_it), out)
    return out


@pytest.mark.full
def test_every_method_runs_under_the_protocol(evaluated):
    result = json.loads((evaluated / "run" / "results.json").read_text())
    rows = result["rows"]
    assert list(rows) == list(TABLE_I)
    for name, r in rows.items():
        assert np.isfinite(r["mse"]) and r["cells"] == 2, name
    # Trained models beat standing still, and nothing beats the noise floor.
    for name in TABLE_I:
        if name not in ("zero_velocity", "noise_floor"):
            assert rows[name]["mse"] < rows["zero_velocity"]["mse"], name
            assert rows[name]["mse"] > rows["noise_floor"]["mse"], name
    # The ratio column pairs each method with ours on the same fold and seed.
    cells = {
        (m, f): json.loads((evaluated / "run" / "cells" / f"{m}_f{f}_s0.json").read_text())["mse"]
        for m in ("cavia", "ours")
        for f in (0, 1)
    }
    ratios = [cells["cavia", f] / cells["ours", f] for f in (0, 1)]
    assert rows["cavia"]["ratio_to_ours"] == pytest.approx(np.mean(ratios))
    assert rows["cavia"]["ratio_to_ours_sd"] == pytest.approx(np.std(ratios, ddof=1))
    table = (evaluated / "run" / "table.md").read_text()
    assert "| **Ours** |" in table and "paper ratio" in table
    # Test users of each cell are the fold's, and never the training users.
    cell = json.loads((evaluated / "run" / "cells" / "ours_f0_s0.json").read_text())
    assert sorted(int(u) for u in cell["per_user"]) == cell["test_users"]


@pytest.mark.full
def test_the_analysis_runs_on_the_kept_checkpoints(evaluated, capsys):
    run = evaluated / "run"
    assert (
        main(["evaluate", "--data", str(evaluated / "d.npz"), "--config", "test", "--out", str(run), "--analysis"]) == 0
    )
    out = capsys.readouterr().out
    assert "| inner steps (1,000 support) | ours | cavia | supervised_finetuned |" in out
    assert "User identification from one batch's embedding" in out
    assert (run / "data_needs.json").exists() and (run / "embeddings.json").exists()


@pytest.mark.full
def test_a_run_resumes_where_it_stopped(evaluated):
    run = evaluated / "run"
    cell = run / "cells" / "maml_f1_s0.json"
    before = {p.name: p.stat().st_mtime_ns for p in (run / "cells").iterdir()}
    cell.unlink()
    assert main(["evaluate", "--data", str(evaluated / "d.npz"), "--config", "test", "--out", str(run)]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (run / "cells").iterdir()}
    assert cell.exists()
    changed = {k for k in after if before.get(k) != after[k]}
    assert changed == {"maml_f1_s0.json"}
