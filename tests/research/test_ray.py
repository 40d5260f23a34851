"""Evaluation cells as Ray tasks on a real local Ray cluster (a head started by the test, 2 CPUs),
against the local executor: the same table, failures retried then reported, a killed run resumed."""

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fastadapt import main
from research.evaluation import PRESETS, evaluate
from tests.service.live import free_port

pytestmark = pytest.mark.full  # a Ray cluster: not in make test-fast

ROOT = Path(__file__).parent.parent.parent
AUTH = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")
METHODS = "zero_velocity,supervised_fixed,supervised_finetuned,ours"
RAY = shutil.which("ray", path=str(Path(sys.executable).parent))


@pytest.fixture(scope="module")
def cluster():
    """A head of 2 CPUs, with a token of its own (newer Ray requires one; older Ray ignores it)."""
    if RAY is None:
        pytest.skip("ray is not installed (pip install '.[ray]')")
    port, saved = free_port(), {k: os.environ.get(k) for k in AUTH}
    os.environ.update({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)})  # the drivers' too
    start = [RAY, "start", "--head", "--num-cpus", "2", "--port", str(port), "--include-dashboard=false"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": str(ROOT)}
    try:
        subprocess.run(start + ["--disable-usage-stats"], check=True, capture_output=True, env=env, timeout=120)
        yield f"127.0.0.1:{port}"
    finally:
        import ray

        ray.shutdown()  # this process too must not stay a driver of a cluster that stops
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120)
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("ray") / "d.npz"
    assert (
        main(["simulate", "--users", "4", "--trials-min", "4", "--trials-max", "4", "--seed", "3", "--out", str(path)])
        == 0
    )
    return path


def _ray_evaluate(data, out, address, *more):
    args = ["evaluate", "--data", str(data), "--config", "test", "--methods", METHODS, "--out", str(out)]
    return main([*args, "--executor", "ray", "--address", address, *more])


def test_ray_cells_give_the_local_executors_table(cluster, data, tmp_path):
    evaluate(str(data), str(tmp_path / "local"), METHODS.split(","), PRESETS["test"], progress=False)
    assert _ray_evaluate(data, tmp_path / "ray", cluster) == 0
    assert (tmp_path / "ray" / "table.md").read_text() == (tmp_path / "local" / "table.md").read_text()
    # Written by the driver where the local executor writes them: cells and kept checkpoints.
    local = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*.json"))
    assert sorted(p.relative_to(tmp_path / "ray") for p in (tmp_path / "ray").rglob("*.json")) == local


def test_a_failing_cell_is_retried_then_reported_and_the_others_finish(cluster, data, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "ours_f0_s0.json").write_text("{ not a checkpoint")  # what the cell reads, broken
    assert _ray_evaluate(data, out, cluster, "--retries", "1") == 1
    printed = capsys.readouterr()
    assert "ours fold 0 seed 0: FAILED after 2 tries:" in printed.out
    assert "1 cells failed: ours fold 0 seed 0" in printed.err
    cells = sorted(p.name for p in (out / "cells").glob("*.json"))
    assert len(cells) == 7 and "ours_f0_s0.json" not in cells


def test_a_killed_run_resumes_without_redoing_written_cells(cluster, data, tmp_path):
    out = tmp_path / "killed"
    # Four cells, two untrained and two trained for 30 steps (seconds each): the run is killed (within
    # a poll of its second cell) before all four are written, and the rerun is short.
    args = [sys.executable, "-m", "fastadapt", "evaluate", "--data", str(data), "--config", "test", "--steps", "30"]
    args += ["--methods", "zero_velocity,ours", "--out", str(out), "--executor", "ray", "--address", cluster]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list((out / "cells").glob("*.json"))) < 2:
        assert time.monotonic() < deadline and proc.poll() is None, "no cell written"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    assert 2 <= len(written) < 4
    again = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{len(written)} cells done, {4 - len(written)} to run" in again.stdout
    assert all((out / "cells" / name).stat().st_mtime_ns == t for name, t in written.items())
    assert len(list((out / "cells").glob("*.json"))) == 4


def test_an_unreachable_cluster_is_one_line(data, tmp_path, capsys):
    assert _ray_evaluate(data, tmp_path / "x", f"127.0.0.1:{free_port()}") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: cannot reach the Ray cluster at 127.0.0.1:") and len(err.splitlines()) == 1


def test_without_ray_installed_the_command_says_what_to_install(data, tmp_path):
    block = (
        "import sys\n"
        "class B:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'ray': raise ModuleNotFoundError(name=name)\n"
        "sys.meta_path.insert(0, B())\n"
        "from fastadapt import main\n"
        f"sys.exit(main(['evaluate', '--data', {str(data)!r}, '--config', 'test', '--methods', 'zero_velocity', "
        f"'--out', {str(tmp_path / 'o')!r}, '--executor', 'ray']))\n"
    )
    out = subprocess.run([sys.executable, "-c", block], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.strip() == "error: --executor ray needs Ray: pip install '.[ray]'"
