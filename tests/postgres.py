"""PostgreSQL helpers of the tests: a schema of its own per test."""

import uuid


def pg_schema_url(database_url: str) -> str:
    """A new, empty schema of the test database; the URL makes it the only one on the search path."""
    import psycopg

    schema = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(database_url.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    return f"{database_url}?options=-csearch_path%3D{schema}"
