from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from service.db import make_engine
from service.migrate import alembic_config, upgrade_to_head
from service.orm import Base


def test_upgrading_an_empty_database_gives_the_orm_schema(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'empty.db'}")
    upgrade_to_head(engine)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert diff == []
        tables = set(inspect(conn).get_table_names())
        assert {"users", "embeddings", "alembic_version"} <= tables
        head = ScriptDirectory.from_config(alembic_config()).get_current_head()
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == head


def test_an_existing_database_keeps_its_rows_through_an_upgrade(make_client, support, tmp_path):
    client = make_client()
    for user in ("a", "b"):
        client.post("/adapt", json={"user_id": user, "support": support})
    client.post("/adapt", json={"user_id": "a", "support": support})
    client.__exit__(None, None, None)

    engine = make_engine(f"sqlite:///{tmp_path / 'store.db'}")
    upgrade_to_head(engine)  # the upgrade every start-up runs
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM embeddings")).scalar() == 3
    again = make_client()
    assert again.get("/users/a").json()["current_version"] == 2
    assert len(again.get("/users/a/embeddings").json()["embeddings"]) == 2


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 10_000
