"""The CLI end to end: assess (and --record), and one-line errors instead of tracebacks."""

import json
import shutil

import pytest

from fastadapt import main
from research.data import save_npz


@pytest.fixture(scope="module")
def data_path(small_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "d.npz"
    save_npz(small_dataset, path)
    return path


def test_assess_prints_the_table_and_records_the_summary(trained, data_path, tmp_path, capsys):
    stem = tmp_path / "c"
    for suffix in (".safetensors", ".json"):
        shutil.copy(trained.with_suffix(suffix), stem.with_suffix(suffix))
    assert main(["assess", "--checkpoint", str(stem), "--data", str(data_path), "--repeats", "1", "--record"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 6  # one per user of the dataset
    assert "| mean ± sd |" in out and "users better adapted than population:" in out
    evaluation = json.loads(stem.with_suffix(".json").read_text())["evaluation"]
    assert evaluation["users"] == 6 and evaluation["repeats"] == 1
    assert 0 < evaluation["adapted_mse"] < evaluation["zero_velocity_mse"]


def _corrupt(trained, tmp_path):
    stem = tmp_path / "bad"
    shutil.copy(trained.with_suffix(".json"), stem.with_suffix(".json"))
    stem.with_suffix(".safetensors").write_bytes(trained.with_suffix(".safetensors").read_bytes()[:-100])
    return stem


@pytest.mark.parametrize(
    "args, message",
    [
        (["assess", "--checkpoint", "{tmp}/missing", "--data", "{data}"], "no such file"),
        (["assess", "--checkpoint", "{bad}", "--data", "{data}"], "corrupted"),
        (["assess", "--checkpoint", "{trained}", "--data", "{tmp}/missing.npz"], "no such file"),
        (["train", "--data", "{tmp}/missing.npz", "--out", "{tmp}/x"], "no such file"),
        (["train", "--data", "{data}", "--method", "nope", "--out", "{tmp}/x"], "unknown method"),
        (["train", "--data", "{data}", "--target", "velocity", "--out", "{tmp}/x"], "target must be"),
        (["evaluate", "--data", "{tmp}/missing.npz", "--out", "{tmp}/run"], "no such file"),
        (["import-csv", "{tmp}/missing.csv", "--out", "{tmp}/x.npz"], "No such file"),
        (["serve", "--checkpoint", "{tmp}/missing"], "FASTADAPT_CHECKPOINT"),
    ],
)
def test_bad_paths_checkpoints_and_data_give_one_line(args, message, trained, data_path, tmp_path, capsys):
    values = {"tmp": tmp_path, "data": data_path, "trained": trained, "bad": _corrupt(trained, tmp_path)}
    code = main([a.format(**values) for a in args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err, err


def test_without_recent_reads_each_query_row_alone(trained, trained_window, data_path):
    from research.assess import assess, without_recent

    # A one-step model reads no window: the same draws give the same numbers.
    one_step = [u["adapted_mse"] for u in assess(trained, data_path, repeats=1)["per_user"]]
    assert [u["adapted_mse"] for u in without_recent(trained, data_path, repeats=1)["per_user"]] == one_step
    with_window = assess(trained_window, data_path, repeats=1)["adapted_mse"]
    assert without_recent(trained_window, data_path, repeats=1)["adapted_mse"] != with_window
