import json

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from service.store.db import make_engine
from service.store.migrate import alembic_config, upgrade_to_head
from service.store.orm import Base
from tests.postgres import store_engine


def test_upgrading_an_empty_database_gives_the_orm_schema(store_url):
    with store_engine(store_url) as engine:
        upgrade_to_head(engine)
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
            assert diff == []
            tables = set(inspect(conn).get_table_names())
            assert {"users", "embeddings", "alembic_version"} <= tables
            head = ScriptDirectory.from_config(alembic_config()).get_current_head()
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == head


def _upgrade_to(engine, revision: str) -> None:
    cfg = alembic_config()
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


@pytest.mark.full  # a live server or a store upgrade: seconds, in the full suite
def test_a_database_of_the_first_revision_keeps_its_rows_through_the_upgrade(make_client, support, store_url):
    import numpy as np

    from service.store.queries import pack_support

    engine = make_engine(store_url)
    _upgrade_to(engine, "0001")
    zone = "+00" if engine.dialect.name == "postgresql" else ""  # SQLite keeps the naive text as it is
    arrays = {k: np.asarray(v, np.float32) for k, v in support.items()}
    with engine.begin() as conn:
        stamps = {"c": f"2026-01-01 10:00:00{zone}", "u": f"2026-01-02 10:00:00{zone}"}
        conn.execute(text("INSERT INTO users VALUES ('old', 2, :c, :u)"), stamps)
        for v in (1, 2):
            conn.execute(
                text(
                    "INSERT INTO embeddings (user_id, version, model_version, vector, support_mse_before, "
                    "support_mse_after, n_support, support_dims, support, created_at) VALUES "
                    "('old', :v, :mv, :vec, 1e-5, 5e-6, 300, :dims, :blob, :u)"
                ),
                {
                    "v": v,
                    "mv": "m",
                    "vec": json.dumps([0.01 * v] * 32),
                    "dims": json.dumps({"state": 12, "robot": 2, "human": 2}),
                    "blob": pack_support(arrays),
                    "u": stamps["u"],
                },
            )
    engine.dispose()
    client = make_client()  # the start-up upgrades 0001 -> head
    with store_engine(store_url) as engine, engine.connect() as conn:
        head = ScriptDirectory.from_config(alembic_config()).get_current_head()
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == head
        assert conn.execute(text("SELECT count(*) FROM embeddings")).scalar() == 2
    user = client.get("/users/old").json()
    assert user["current_version"] == 2 and user["current"]["embedding"] == [0.02] * 32
    assert user["current"]["created_by"] is None and user["created_at"] == "2026-01-01T10:00:00Z"
    assert client.get("/users/old/embeddings").json()["total"] == 2
    assert client.post("/adapt", json={"user_id": "old", "support": support}).json()["version"] == 3


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 10_000


def test_a_new_revision_follows_the_head_and_finds_nothing_when_the_orm_has_not_changed(tmp_path):
    from service.store.migrate import head_revision, new_revision

    path = new_revision("Nothing: yet!", directory=tmp_path)
    text = path.read_text()
    assert path.name == f"{int(head_revision()) + 1:04d}_nothing_yet.py"
    assert f'down_revision = "{head_revision()}"' in text or f"down_revision = '{head_revision()}'" in text
    upgrade = text[text.index("def upgrade") : text.index("def downgrade")]
    assert "op." not in upgrade  # the ORM and the migrations agree
