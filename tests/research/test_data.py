import numpy as np
import pytest

from fastadapt import main
from research.data import DataError, Dataset, import_csv, load_npz, save_npz


def test_npz_round_trip_keeps_arrays_and_meta(small_dataset, tmp_path):
    path = tmp_path / "d.npz"
    save_npz(small_dataset, path)
    back = load_npz(path)
    for k in ("state", "robot", "human", "next_human", "user", "episode"):
        assert np.array_equal(getattr(back, k), getattr(small_dataset, k))
    assert back.meta["sampling_rate_hz"] == 100.0
    assert len(back.meta["true_user_params"]) == 6
    assert back.dims == {"state": 12, "robot": 2, "human": 2}


def test_loading_refuses_non_finite_values_and_says_where(small_dataset):
    bad = small_dataset.robot.copy()
    bad[17, 1] = np.nan
    with pytest.raises(DataError, match="robot: 1 non-finite values, first in row 17"):
        Dataset(**{**_arrays(small_dataset), "robot": bad})


def test_loading_refuses_mismatched_rows_and_groups(small_dataset):
    with pytest.raises(DataError, match="user: has 3 rows"):
        Dataset(**{**_arrays(small_dataset), "user": small_dataset.user[:3]})
    with pytest.raises(DataError, match="human has 2 columns but next_human has 1"):
        Dataset(**{**_arrays(small_dataset), "next_human": small_dataset.next_human[:, :1]})


def test_loading_a_truncated_file_fails_clearly(small_dataset, tmp_path):
    path = tmp_path / "d.npz"
    save_npz(small_dataset, path)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(DataError, match="not a readable .npz"):
        load_npz(path)


def _arrays(d):
    return {k: getattr(d, k) for k in ("state", "robot", "human", "next_human", "user", "episode")}


def _write_csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


HEADER = ["user", "episode", "state_a", "state_b", "state_c", "robot_f", "human_x", "next_human_x"]


def test_import_csv_reads_any_group_sizes(tmp_path):
    rows = [[u, e, 0.1 * i, 1.0, 2.0, 0.5, 0.01 * i, 0.01 * (i + 1)] for u in (3, 4) for e in (0, 1) for i in range(5)]
    _write_csv(tmp_path / "log.csv", HEADER, rows)
    d = import_csv(tmp_path / "log.csv")
    assert d.dims == {"state": 3, "robot": 1, "human": 1}
    assert len(d) == 20 and list(d.users) == [3, 4]
    assert main(["import-csv", str(tmp_path / "log.csv"), "--out", str(tmp_path / "log.npz")]) == 0
    assert len(load_npz(tmp_path / "log.npz")) == 20


@pytest.mark.parametrize(
    "header, rows, message",
    [
        (HEADER[1:], [[0, 1, 2, 3, 4, 5, 6]], "missing column 'user'"),
        (HEADER[:-1], [[0, 0, 1, 2, 3, 4, 5]], "no next_human_\\* columns"),
        (HEADER + ["next_human_y"], [[0, 0, 1, 2, 3, 4, 5, 6, 7]], "1 human_\\* columns but 2 next_human_\\* columns"),
        (HEADER, [[0, 0, 1, 2, "abc", 4, 5, 6]], "line 2, column 'state_c': 'abc' is not a number"),
        (HEADER, [[0, 0, 1, 2, 3, 4, 5, 6], [0, 0, 1, 2, 3, 4, 5, 6]], "user 0 has a single episode"),
    ],
)
def test_import_csv_errors_name_the_problem(tmp_path, header, rows, message):
    _write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(DataError, match=message):
        import_csv(tmp_path / "bad.csv")


@pytest.mark.full  # seconds of simulation: not in make test-fast
def test_simulate_command_writes_a_dataset_and_plots(tmp_path):
    out = tmp_path / "pop.npz"
    assert (
        main(
            [
                "simulate",
                "--users",
                "3",
                "--seed",
                "4",
                "--trials-min",
                "2",
                "--trials-max",
                "3",
                "--out",
                str(out),
                "--plot",
                str(tmp_path / "fig"),
            ]
        )
        == 0
    )
    d = load_npz(out)
    assert len(d.users) == 3 and d.meta["seed"] == 4
    assert (tmp_path / "fig" / "episode.png").stat().st_size > 10_000
    assert (tmp_path / "fig" / "users.png").stat().st_size > 10_000


def test_cli_reports_data_errors_without_a_traceback(tmp_path, capsys):
    assert main(["sim-report", "--data", str(tmp_path / "missing.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
