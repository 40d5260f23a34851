import fcntl
import hashlib
import os
import pickle
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from research.simulated import simulate_dataset
from tests.postgres import store_url_of

ROOT = Path(__file__).resolve().parents[1]


def kept(request, name: str, make: Callable[[Path], None]) -> Path:
    """A trained fixture's checkpoint stem, made once per version of the code that makes it: pytest's
    cache keeps it between runs under a digest of `name`, torch's version and every source file of
    the simulator, the core and research (an edit there trains again). One test process makes it
    while the others wait (a lock), in a folder renamed into place once whole: a run stopped halfway
    leaves no half checkpoint."""
    import torch

    digest = hashlib.sha256(f"{name} {torch.__version__}".encode())
    for path in sorted(p for part in ("airhockey", "models", "research") for p in (ROOT / part).rglob("*.py")):
        digest.update(path.read_bytes())
    cache = getattr(request.config, "cache", None)  # None under `-p no:cacheprovider`: made for this run only
    kept_in = cache.mkdir("trained") if cache is not None else request.getfixturevalue("tmp_path_factory").mktemp(name)
    folder = kept_in / f"{name}-{digest.hexdigest()[:16]}"
    with open(kept_in / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not folder.exists():
            scratch = folder.with_name(f"{folder.name}.partial")
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir()
            make(scratch / name)
            scratch.rename(folder)
    return folder / name


def simulated(request, name: str, make: Callable[[], object]):
    """What `make()` simulates, kept like a trained fixture (`kept`): a test of the simulator itself
    simulates; one that only needs simulated people reads them from the last run."""

    def write(path: Path) -> None:
        with open(path, "wb") as f:
            pickle.dump(make(), f, protocol=pickle.HIGHEST_PROTOCOL)

    with open(kept(request, f"data-{name}", write), "rb") as f:
        return pickle.load(f)


@pytest.fixture(scope="session")
def population(request):
    """`population(**kw)`: `simulate_population(**kw)` kept like `simulated`, for a simulator test
    that reads what a population holds (one about the simulation itself simulates)."""
    from airhockey import simulate_population

    def read(**kw):
        key = hashlib.sha256(repr(sorted(kw.items())).encode()).hexdigest()[:16]
        return simulated(request, f"population-{key}", lambda: simulate_population(**kw))

    return read


@pytest.fixture(scope="session")
def small_dataset(request):
    """6 simulated users x 6 trials: enough for protocol and smoke tests, seconds to make."""
    return simulated(request, "small", lambda: simulate_dataset(n_users=6, seed=11, trials=(6, 6)))


@pytest.fixture(scope="session")
def planned_dataset(request):
    """The same 6 people with planned segments of 20 steps in every trial."""
    from airhockey import Plans

    plans = Plans(horizon=20, gap=(20, 60))
    return simulated(request, "planned", lambda: simulate_dataset(n_users=6, seed=11, trials=(6, 6), plans=plans))


@pytest.fixture(scope="session")
def paired_dataset(request):
    """The same 6 people, 4 counterfactual pairs each (episodes 2j and 2j + 1 are twins)."""
    from airhockey import Plans

    plans = Plans(horizon=20, pairs=True)
    return simulated(request, "paired", lambda: simulate_dataset(n_users=6, seed=11, trials=(4, 4), plans=plans))


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def trained(request, small_dataset):
    """A real (small) model of ours, meta-trained for a few seconds; returns its checkpoint stem."""
    from research.methods import make
    from research.training import train

    def make_it(stem: Path) -> None:
        method = make("ours", hidden=64)
        train(small_dataset, method, steps=300, seed=0, val_users=[5], val_every=300, out=stem, progress=False)

    return kept(request, "small", make_it)


@pytest.fixture(scope="session")
def trained_again(request, small_dataset):
    """A second small checkpoint (another seed): a new model version to switch to."""
    from research.methods import make
    from research.training import train

    def make_it(stem: Path) -> None:
        train(small_dataset, make("ours", hidden=64), steps=300, seed=1, out=stem, progress=False)

    return kept(request, "again", make_it)


@pytest.fixture(scope="session")
def trained_window(request, small_dataset):
    """A small model of ours that reads the last 4 steps of each input block."""
    from research.methods import make
    from research.training import train

    def make_it(stem: Path) -> None:
        train(small_dataset, make("ours", hidden=32, window=4), steps=150, seed=0, out=stem, progress=False)

    return kept(request, "window", make_it)


@pytest.fixture(scope="session")
def trained_reptile_bias(request, small_dataset):
    """Reptile with a 4-step window, served as reptile_bias: a person is an offset of a bias."""
    from research.methods import make
    from research.training import train

    def make_it(stem: Path) -> None:
        train(
            small_dataset, make("reptile_bias_window", hidden=32, window=4), steps=60, seed=0, out=stem, progress=False
        )

    return kept(request, "reptile_bias", make_it)


@pytest.fixture(scope="session")
def trained_horizon(request, trained_reptile_bias, planned_dataset, paired_dataset):
    """A plan forecaster trained for a few updates beside trained_reptile_bias (it reads that model's
    vectors), its regions calibrated on the same people (a test: no people of their own)."""
    from research.horizon.planned import calibrate, train_planned

    def make_it(stem: Path) -> None:
        quiet = lambda m: None  # noqa: E731
        small = dict(batch=32, pair_batch=8, width=64)
        train_planned(trained_reptile_bias, planned_dataset, paired_dataset, 20, 0, stem, log=quiet, **small)
        calibrate(stem, trained_reptile_bias, planned_dataset, 0)

    return kept(request, "horizon", make_it)


# PostgreSQL: the real server of every machine of this project (127.0.0.1:5432, trust, database
# `test`). Each test run makes a database of its own and each test a schema in it.
PG_ADMIN = os.environ.get("FASTADAPT_TEST_PG", "postgresql://postgres@127.0.0.1:5432/test")
PG_START = "pg_ctlcluster --skip-systemctl-redirect $(ls /etc/postgresql) main start"


@pytest.fixture(scope="session")
def pg_database():
    """A fresh database for this test run (dropped at the end), as a SQLAlchemy URL."""
    import psycopg

    name = f"fastadapt_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    try:
        with psycopg.connect(PG_ADMIN, autocommit=True, connect_timeout=3) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
    except psycopg.OperationalError as e:
        reason = f"PostgreSQL is not reachable at {PG_ADMIN} ({str(e).strip()[:120]}); start it with: {PG_START}"
        if os.environ.get("CI") == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    admin = psycopg.conninfo.conninfo_to_dict(PG_ADMIN)
    yield f"postgresql+psycopg://{admin.get('user', 'postgres')}@{admin['host']}:{admin.get('port', 5432)}/{name}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def pytest_collection_modifyitems(items):
    """Everything on PostgreSQL belongs to the full suite (`make test`); the fast loop
    (`make test-fast`) runs the same tests on SQLite only."""
    for item in items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        if params.get("store_url") == "postgresql" or "pg_database" in item.fixturenames:
            item.add_marker(pytest.mark.full)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path):
    """The store every service test runs against: a SQLite file, and a real PostgreSQL server."""
    return store_url_of(request, tmp_path)


@pytest.fixture(scope="session")
def calibrated_window(request, trained_reptile_bias):
    """trained_reptile_bias (the kind of model the stream is answered by) with its region calibrated
    on 4 people it was not trained on (`fastadapt calibrate`): regions and online adaptation on."""
    from models.checkpoint import update_info
    from research.online import Draw, calibrate

    def make_it(stem: Path) -> None:
        for ext in (".json", ".safetensors"):
            shutil.copy(str(trained_reptile_bias) + ext, str(stem) + ext)
        others = simulate_dataset(n_users=4, seed=12, trials=(5, 5))
        draw = Draw(support_trials=2, session_trials=3, later_trials=0)
        update_info(stem, calibration=calibrate(stem, others, draw=draw))

    return kept(request, "calibrated", make_it)
