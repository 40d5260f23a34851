"""A model switch without losing anyone: re-adaptation from the stored support sets."""

import numpy as np
import pytest

from fastadapt import main
from models.api import Model
from service.store import queries
from service.store.db import session_factory
from service.values import Caller, NewEmbedding
from tests.postgres import store_engine
from tests.service.data import support_of

PEOPLE = (0, 1, 2)


def _row(support, i=10):
    return {k: support[k][i] for k in ("state", "robot", "human")}


@pytest.mark.full
def test_readapt_moves_everyone_to_the_new_model_and_both_models_keep_serving(
    make_client, store_url, small_dataset, trained, trained_again, capsys
):
    old = make_client()
    supports = {f"u{u}": support_of(small_dataset, u) for u in PEOPLE}
    for user, s in supports.items():
        assert old.post("/adapt", json={"user_id": user, "support": s}).status_code == 200
    # One stored support from another task (3 state columns): it cannot be re-adapted.
    odd = {k: np.ones((20, 3 if k == "state" else 2), np.float32) for k in ("state", "robot", "human", "next_human")}
    with store_engine(store_url) as engine, session_factory(engine, write=True)() as s:
        new = NewEmbedding(np.zeros(32), "other-task", 1.0, 1.0, odd)
        queries.add_embedding(s, "odd", new, Caller("test", "operator"), 100)

    assert main(["readapt", "--checkpoint", str(trained_again), "--database-url", store_url]) == 1
    out = capsys.readouterr().out
    assert "re-adapted 3 people" in out and "could not re-adapt odd: its support has widths" in out

    new_version = Model(trained_again).version
    new = make_client(checkpoint=trained_again)
    for user, s in supports.items():
        p = new.post("/predict", json={"user_id": user, **_row(s)})
        assert p.status_code == 200 and p.json()["model_version"] == new_version and p.json()["embedding_version"] == 2
        current = new.get(f"/users/{user}").json()["current"]
        assert current["model_version"] == new_version and current["created_by"].startswith("cli:")
        assert current["support_mse_after"] < current["support_mse_before"]  # better than φ = 0
        versions = new.get(f"/users/{user}/embeddings").json()["embeddings"]
        assert [h["model_version"] for h in versions] == [Model(trained).version, new_version]
    # The old model's server keeps serving each person's old embedding.
    old.app.state.services.feed.catch_up()
    for user, s in supports.items():
        p = old.post("/predict", json={"user_id": user, **_row(s)})
        assert p.status_code == 200 and p.json()["embedding_version"] == 1

    # Resumable: a second run finds nobody left but the one it cannot do.
    assert main(["readapt", "--checkpoint", str(trained_again), "--database-url", store_url]) == 1
    assert "re-adapted 0 people" in capsys.readouterr().out


@pytest.mark.full
def test_readapt_one_person_over_http(make_client, small_dataset, trained_again):
    old = make_client()
    s = support_of(small_dataset, 3)
    assert old.post("/adapt", json={"user_id": "one", "support": s}).status_code == 200
    new = make_client(checkpoint=trained_again)
    r = new.post("/predict", json={"user_id": "one", **_row(s)})
    assert r.status_code == 409 and r.json()["error"] == "stale_embedding"
    r = new.post("/users/one/readapt")
    assert r.status_code == 200 and r.json()["version"] == 2
    assert new.post("/predict", json={"user_id": "one", **_row(s)}).json()["embedding_version"] == 2
    assert new.post("/users/nobody/readapt").status_code == 404
    robot = {"Authorization": f"Bearer {new.keys['robot']}"}
    assert new.post("/users/one/readapt", headers=robot).status_code == 403
