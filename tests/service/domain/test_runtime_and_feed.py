"""The runtime and the change feed without HTTP: two processes' worth of runtimes on one real
SQLite store, a person registered and deleted through the domain's use cases, each runtime
learning of it only through its own feed."""

import asyncio
from datetime import UTC, datetime

import numpy as np
import pytest

from models.api import Model
from service.domain import forecasting
from service.domain.access import KeyRing
from service.domain.feed import ChangeFeed
from service.domain.offload import Offload
from service.domain.quality import LiveQuality
from service.domain.runtime import Models, NewVersion, Runtime
from service.domain.users import Worker, delete, register
from service.errors import StaleEmbedding, UnknownUser
from service.settings import Settings
from service.start.prepare import open_store
from service.store.db import session_factory
from service.values import Caller
from tests.service.data import support_of

OPERATOR = Caller("op", "operator")


@pytest.fixture
def store(trained, tmp_path):
    engine = open_store(Settings(checkpoint=trained, database_url=f"sqlite:///{tmp_path / 's.db'}"))
    yield engine, session_factory(engine), session_factory(engine, write=True)
    engine.dispose()


def _feed(engine, sessions, runtime) -> ChangeFeed:
    feed = ChangeFeed(engine, sessions, runtime, KeyRing(enabled=False), interval_s=60)
    feed.load()
    return feed


def _support(d, user) -> dict:
    return {k: np.asarray(v, np.float32) for k, v in support_of(d, user, 200).items()}


def test_a_registration_and_a_delete_reach_another_runtime_through_the_feed(trained, store, small_dataset):
    engine, reads, writes = store
    models = Models(Model(trained))
    here, there = Runtime(models, 1, 1), Runtime(models, 1, 1)
    feed = _feed(engine, reads, there)
    worker = Worker(Settings(keep_versions=5), models, writes)
    row, new, _ = register(worker, "ann", _support(small_dataset, 1), OPERATOR)
    assert new and row.version == 1
    here.remember(row)
    with pytest.raises(UnknownUser):
        there.cached("ann")
    assert feed.catch_up() == 1
    assert there.cached("ann").embedding_version == 1
    np.testing.assert_allclose(there.cached("ann").phi, here.cached("ann").phi)
    x = np.concatenate([small_dataset.state[0], small_dataset.robot[0], small_dataset.human[0]]).astype(np.float32)
    np.testing.assert_array_equal(there.predict_row("ann", x)[0], here.predict_row("ann", x)[0])
    assert delete(writes, here, LiveQuality(here, Settings().quality()), "ann", OPERATOR)
    with pytest.raises(UnknownUser):
        here.cached("ann")
    feed.catch_up()
    with pytest.raises(UnknownUser):
        there.cached("ann")
    assert feed.catch_up() == 0  # nothing new: a poll changes nothing


def test_a_version_never_goes_back_and_another_models_is_refused(trained):
    model = Model(trained)
    runtime = Runtime(Models(model), 1, 1)
    phi = [0.0] * model.embedding_dim
    made = datetime.now(UTC)
    runtime.remember(NewVersion("bo", 3, model.version, phi, made, 1.0))
    runtime.remember(NewVersion("bo", 2, model.version, [1.0] * model.embedding_dim, made, 1.0))
    assert runtime.cached("bo").embedding_version == 3
    runtime.forget("bo", 3)
    runtime.remember(NewVersion("bo", 3, model.version, phi, made, 1.0))  # a late echo of the deleted version
    with pytest.raises(UnknownUser):
        runtime.cached("bo")
    runtime.remember(NewVersion("cy", 1, "0123456789abcdef", phi, made, 1.0))  # another model's embedding
    with pytest.raises(StaleEmbedding):
        runtime.cached("cy")


def test_the_runtime_forecasts_by_rolling_the_answering_model_out(trained, small_dataset):
    model = Model(trained)
    runtime = Runtime(Models(model), 1, 1)
    phi, _ = model.adapt(*(np.asarray(v, np.float32) for v in support_of(small_dataset, 2, 200).values()))
    runtime.remember(NewVersion("di", 1, model.version, list(phi), datetime.now(UTC), 1.0))
    d = small_dataset
    x = np.concatenate([d.state[5], d.robot[5], d.human[5]]).astype(np.float32)
    reference = np.repeat(d.human[5][None, None], 10, 1).astype(np.float32)
    gains = np.array([[200.0, 4.0, 6.0]], np.float32)
    # In this process's threads; a hand bound the test's rows keep.
    rollouts = Offload(0, context=forecasting.Forecaster.of(runtime, hand_bound=10.0))
    forecast = forecasting.forecast_for(runtime, rollouts, runtime.cached("di"), False, x, None, reference, gains)
    rolled, user, version = asyncio.run(forecast)
    pos, vel = rolled.positions, rolled.velocities
    assert pos.shape == vel.shape == (1, 10, 2) and version == model.version and user.embedding_version == 1
    np.testing.assert_allclose(pos[0, 0], runtime.predict_row("di", x)[0], atol=1e-6)
