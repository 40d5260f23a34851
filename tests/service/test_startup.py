"""What a start-up does to its own process, observed in a fresh interpreter each time (an earlier
test in this one may already have frozen the heap or set the BLAS threads)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent.parent

PROBE = """
import gc, json, sys
from threadpoolctl import threadpool_info
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import Settings

blas = lambda: sorted({p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"})
before = {"frozen": gc.get_freeze_count(), "blas": blas()}
with TestClient(create_app(Settings(database_url=sys.argv[1], blas_threads=1))) as c:
    ready = c.get("/readyz").json()
    after = {"frozen": gc.get_freeze_count(), "blas": blas()}
research = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps({"before": before, "after": after, "ready": ready, "research": research}))
"""

# A serving install has none of these: importing one fails as it would there.
BLOCK = """
import sys
BLOCKED = {"research", "airhockey", "matplotlib", "sklearn", "tqdm"}
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: not in a serving install)", name=name)
sys.meta_path.insert(0, _Block())
"""


@pytest.fixture(scope="module")
def probe(tmp_path_factory) -> dict:
    tmp_path = tmp_path_factory.mktemp("startup")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    out = subprocess.run(
        [sys.executable, "-c", BLOCK + PROBE, f"sqlite:///{tmp_path / 's.db'}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.full
def test_start_up_freezes_its_heap_and_holds_blas_to_its_setting(probe):
    r = probe
    assert r["before"] == {"frozen": 0, "blas": [2]}
    assert r["after"]["frozen"] > 10_000  # torch, the model and the libraries
    assert r["after"]["blas"] == [1]


@pytest.mark.full
def test_the_service_serves_without_the_research_code(probe):
    r = probe
    assert r["ready"]["status"] == "ready" and r["research"] == []


def _corrupted(trained: Path, tmp_path: Path) -> Path:
    bad = tmp_path / "bad"
    for suffix in (".safetensors", ".json"):
        shutil.copy(trained.with_suffix(suffix), bad.with_suffix(suffix))
    w = bad.with_suffix(".safetensors")
    w.write_bytes(w.read_bytes()[:-10])
    return bad


@pytest.mark.full
def test_every_way_to_start_fails_with_the_same_one_line():
    """`fastadapt serve`, `uvicorn --factory` and the app factory itself (as the processes of
    `serve --workers N` call it) share one start-up path: the same one line."""
    env = {**os.environ, "FASTADAPT_DATABASE_URL": "postgresql+psycopg://nobody@127.0.0.1:1/none"}
    starts = {
        "serve": [sys.executable, "-m", "fastadapt", "serve"],
        "uvicorn": [sys.executable, "-m", "uvicorn", "--factory", "service.app:create_app"],
        "factory": [sys.executable, "-c", "from service.app import create_app; create_app()"],
    }
    pipes = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True}
    running = {name: subprocess.Popen(c, cwd=ROOT, env=env, **pipes) for name, c in starts.items()}
    lines = {}
    for name, proc in running.items():  # started together: each spends seconds importing
        _, err = proc.communicate(timeout=120)
        assert proc.returncode != 0, name
        lines[name] = err.strip().splitlines()
    assert all(len(v) == 1 for v in lines.values()), lines
    assert lines["serve"] == lines["uvicorn"] == lines["factory"]
    assert lines["serve"][0].startswith("error: FASTADAPT_DATABASE_URL: cannot open the database")


@pytest.mark.parametrize(
    "setting, value, line",
    [
        ("checkpoint", "CORRUPTED", "FASTADAPT_CHECKPOINT: "),
        ("port", 70000, "FASTADAPT_PORT: "),
        ("max_support", 0, "FASTADAPT_MAX_SUPPORT: "),
        ("window_checkpoint", "/no/such/stem", "FASTADAPT_WINDOW_CHECKPOINT: "),
        ("window_checkpoint", "ONE_STEP", "FASTADAPT_WINDOW_CHECKPOINT: "),  # it must read a window
    ],
)
def test_a_setting_or_checkpoint_it_cannot_use_stops_the_factory_with_its_line(setting, value, line, trained, tmp_path):
    from service.app import create_app
    from service.start.prepare import StartupError, load_settings

    value = {"CORRUPTED": lambda: str(_corrupted(trained, tmp_path)), "ONE_STEP": lambda: str(trained)}.get(
        value, lambda: value
    )()
    overrides = {"database_url": f"sqlite:///{tmp_path / 's.db'}", setting: value}
    with pytest.raises(StartupError) as e:
        create_app(load_settings(overrides))
    assert str(e.value).startswith(line) and "\n" not in str(e.value)
    assert e.value.code == f"error: {e.value}"  # what Python prints when nobody catches it


@pytest.mark.full  # a live server or a store upgrade: seconds, in the full suite
def test_the_predict_plane_reads_the_schema_and_never_writes_it(trained, tmp_path):
    """It starts on a read-only SQLite file at the schema's head, and refuses a store that is not,
    leaving it as it found it."""
    import sqlite3

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from service.start.prepare import StartupError, open_store, prepare

    db = tmp_path / "s.db"
    open_store(Settings(checkpoint=trained, database_url=f"sqlite:///{db}")).dispose()  # as a control plane does
    before = db.read_bytes()
    ro = f"sqlite:///file:{db}?mode=ro&uri=true"
    with TestClient(create_app(Settings(checkpoint=trained, database_url=ro, plane="predict"))) as c:
        assert c.get("/readyz").json()["status"] == "ready"
    assert db.read_bytes() == before
    empty = tmp_path / "empty.db"
    with pytest.raises(StartupError, match="never migrates: start a control plane"):
        prepare(Settings(checkpoint=trained, database_url=f"sqlite:///{empty}", plane="predict", schema_wait_s=0))
    with sqlite3.connect(empty) as conn:
        assert conn.execute("SELECT count(*) FROM sqlite_master").fetchone() == (0,)


def test_a_renamed_setting_is_read_under_its_old_name_with_a_warning_and_the_new_name_wins(monkeypatch):
    from service.settings import Settings

    monkeypatch.setenv("FASTADAPT_QUALITY_WINDOW_S", "30")
    with pytest.warns(FutureWarning, match="FASTADAPT_QUALITY_SPAN_S"):
        assert Settings().quality_span_s == 30
    monkeypatch.setenv("FASTADAPT_QUALITY_SPAN_S", "20")
    with pytest.warns(FutureWarning):
        assert Settings().quality_span_s == 20
