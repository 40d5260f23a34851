"""The change feed's lean query gives what the full reload gives, for every kind of person."""

import numpy as np

from service.store import queries
from service.store.db import make_engine, session_factory
from service.store.migrate import upgrade_to_head
from service.values import Caller, NewEmbedding

SUPPORT = {k: np.zeros((10, w), np.float32) for k, w in (("state", 12), ("robot", 2), ("human", 2), ("next_human", 2))}


def test_serving_of_matches_serving_rows(store_url):
    engine = make_engine(store_url)
    upgrade_to_head(engine)
    sessions, caller = session_factory(engine, write=True), Caller("t", "operator")

    def add(user, model):
        new = NewEmbedding(np.random.rand(32), model, 1, 0.5, SUPPORT)
        with sessions() as s:
            queries.add_embedding(s, user, new, caller, 10)

    add("ours-only", "A")
    add("ours-only", "A")
    add("ours-then-other", "A")
    add("ours-then-other", "B")  # newest is another model's: A's newest is served
    add("other-only", "B")  # none of A: its newest of any model, to say which it has
    add("other-only", "B")
    add("deleted", "A")
    with sessions() as s:
        queries.delete_user(s, "deleted", caller)
    users = ["ours-only", "ours-then-other", "other-only", "deleted", "nobody"]
    with sessions() as s:
        full = {(r.user_id, r.version, r.model_version) for r in queries.serving_rows(s, "A", users)}
    with engine.connect() as conn:
        lean = {(r.user_id, r.version, r.model_version) for r in queries.serving_of(conn, "A", users)}
    assert lean == full == {("ours-only", 2, "A"), ("ours-then-other", 1, "A"), ("other-only", 2, "B")}
    engine.dispose()


def test_automatic_versions_never_push_out_the_newest_an_operator_made(store_url):
    from sqlalchemy import select

    from service.store.keys import AUTOMATIC
    from service.store.orm import Embedding

    engine = make_engine(store_url)
    upgrade_to_head(engine)
    sessions = session_factory(engine, write=True)

    def add(who):
        with sessions() as s:
            queries.add_embedding(s, "p", NewEmbedding(np.zeros(32), "A", 1, 0.5, SUPPORT), who, 2)

    def kept():
        with sessions() as s:
            return sorted(s.scalars(select(Embedding.version).where(Embedding.user_id == "p")))

    operator, auto = Caller("op", "operator"), Caller(AUTOMATIC, "operator")
    add(operator)
    for _ in range(3):
        add(auto)
    assert kept() == [1, 3, 4]  # two newest, and the operator's
    add(operator)
    add(auto)
    assert kept() == [5, 6]
    engine.dispose()
