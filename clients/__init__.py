"""Callers of the HTTP contract: the demo."""
