"""Alembic environment and versions of the embedding store."""
