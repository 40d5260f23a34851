"""Engine and sessions. SQLite gets WAL, a busy timeout and foreign keys; its write transactions
take the write lock up front (BEGIN IMMEDIATE), so concurrent adapts queue instead of one failing
on a lock upgrade, while reads stay concurrent."""

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

SQLITE_BUSY_TIMEOUT_MS = 10_000
WRITE = "fastadapt_write"


def make_engine(url: str, pool_size: int = 5, pool_timeout_s: float = 10, connect_timeout_s: int = 5) -> Engine:
    if not url.startswith("sqlite"):
        return create_engine(
            url,
            pool_pre_ping=True,  # a connection the server dropped (restart, outage) is replaced, not used
            pool_size=pool_size,
            max_overflow=pool_size,
            pool_timeout=pool_timeout_s,
            connect_args={"connect_timeout": connect_timeout_s},
            hide_parameters=True,  # tracebacks must not print user ids or embeddings
        )
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000},
        hide_parameters=True,  # tracebacks must not print user ids or embeddings
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        dbapi_conn.isolation_level = None  # let SQLAlchemy's "begin" below decide how transactions start
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get(WRITE) else "BEGIN")

    return engine


def session_factory(engine: Engine, write: bool = False) -> sessionmaker[Session]:
    bind = engine.execution_options(**{WRITE: True}) if write else engine
    return sessionmaker(bind, expire_on_commit=False)
