"""Apply the Alembic migrations (migrations/) to a database. The scripts are found by their
package's location, not imported: migrations/env.py imports the store's tables, not the reverse."""

from importlib.util import find_spec
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, text

from service.store.db import WRITE

MIGRATION_LOCK = 7_241_002

SCRIPTS = Path(str(getattr(find_spec("migrations"), "origin", ""))).parent


def alembic_config(url: str | None = None) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(SCRIPTS))
    if url:
        cfg.set_main_option("sqlalchemy.url", url)
    return cfg


def upgrade_to_head(engine: Engine) -> None:
    """Migrate, one process at a time: several workers or replicas starting together queue here
    (SQLite's write lock taken up front; an advisory lock on PostgreSQL) and the later ones find
    the schema at head already."""
    cfg = alembic_config()
    with engine.execution_options(**{WRITE: True}).begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK})
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError(f"no migrations in {SCRIPTS}")
    return head


def new_revision(message: str, directory: Path = SCRIPTS / "versions") -> Path:
    """Write the next migration, `NNNN_<message>.py` (alembic's file name): what autogenerate finds between the ORM
    (service/store/orm.py) and a scratch SQLite database at the current head. Read it and edit it
    before committing: autogenerate misses renames and server defaults."""
    import os
    import tempfile

    from alembic.script import Script

    from service.store.db import make_engine

    cfg, head = alembic_config(), head_revision()
    cfg.set_main_option("path_separator", "os")
    cfg.set_main_option(
        "version_locations", os.pathsep.join(dict.fromkeys([str(SCRIPTS / "versions"), str(directory)]))
    )
    with tempfile.TemporaryDirectory() as tmp:
        engine = make_engine(f"sqlite:///{Path(tmp) / 'head.db'}")
        upgrade_to_head(engine)
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            script = command.revision(
                cfg, message, autogenerate=True, rev_id=f"{int(head) + 1:04d}", version_path=str(directory)
            )
        engine.dispose()
    if not isinstance(script, Script):
        raise RuntimeError(f"alembic wrote no single revision: {script!r}")
    return Path(script.path)


if __name__ == "__main__":  # python -m service.store.migrate "what changes" (make migration MESSAGE=...)
    import sys

    print(f"wrote {new_revision(' '.join(sys.argv[1:]) or 'change')}")
