"""The tests' stores: a PostgreSQL schema of its own per test, and engines that close what they open."""

import uuid
from collections.abc import Iterator
from contextlib import contextmanager


def pg_schema_url(database_url: str) -> str:
    """A new, empty schema of the test database; the URL makes it the only one on the search path."""
    import psycopg

    schema = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(database_url.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    return f"{database_url}?options=-csearch_path%3D{schema}"


def store_url_of(request, folder) -> str:
    """The store of a fixture parametrized by "sqlite" and "postgresql": a SQLite file in `folder`,
    or a schema of the run's PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{folder / 'store.db'}"
    return pg_schema_url(request.getfixturevalue("pg_database"))


@contextmanager
def store_engine(url: str) -> Iterator:
    """An engine on a test's store, disposed at the end: its pooled connections are closed, not
    left to the garbage collector (a PostgreSQL connection warns then)."""
    from service.store.db import make_engine

    engine = make_engine(url)
    try:
        yield engine
    finally:
        engine.dispose()
