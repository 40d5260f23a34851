"""The use cases that change who is served, each in one place: register a person from a support
set, and delete them. (Re-adaptation, from stored or live rows, is `readapt` in
service/domain/readapt.py.) HTTP parses and checks before, and encodes after, one call of these."""

from sqlalchemy.orm import Session, sessionmaker

from service.domain.adapting import adapted
from service.domain.runtime import Models, Runtime
from service.errors import UnknownUser
from service.store import queries
from service.store.keys import Caller
from service.store.orm import Embedding


def register(
    sessions: sessionmaker[Session],
    models: Models,
    user_id: str,
    support: dict,
    caller: Caller,
    keep_versions: int,
    idem: queries.Idempotency | None = None,
) -> tuple[Embedding, bool, float]:
    """A checked support set → the person's next version, stored with its audit record and
    change-feed entry in one transaction. Returns (the version's row, whether it is new rather
    than the one an earlier request with the same Idempotency-Key made, the adaptation's
    seconds). BadInput for a support the model cannot use; IdempotencyConflict for a key reused
    with another body."""
    new, seconds = adapted(models, support)
    with sessions() as s:
        row, earlier = queries.add_embedding(s, user_id, new, caller, keep_versions, idem)
    if earlier is None:
        return row, True, seconds
    with sessions() as s:  # a retry: the version it made, read after the commit
        row = queries.embedding_version(s, *earlier)
    if row is None:  # deleted since the check inside the transaction
        raise UnknownUser(user_id)
    return row, False, seconds


def refuse_registration(sessions: sessionmaker[Session], caller: Caller, user_id: str, code: str) -> None:
    """A refused registration still leaves its audit trace (where the store can take it)."""
    with sessions() as s:
        queries.record_refusal(s, caller, "adapt", user_id, code)


def delete(sessions: sessionmaker[Session], runtime: Runtime, user_id: str, caller: Caller) -> bool:
    """Remove every version and support set of the person and stop serving them here (other
    processes follow through the change feed). False for nobody."""
    with sessions() as s:
        version = queries.delete_user(s, user_id, caller)
    if version is None:
        return False
    runtime.forget(user_id, version)
    return True
