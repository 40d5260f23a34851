"""The use cases that change who is served, each in one place: register a person from a support
set, re-adapt them (from their stored support or from live rows; from the route, the drift policy
or the CLI) and delete them. HTTP parses and checks before, and encodes after, one call of these.

Registration and re-adaptation run in an adapt process (service/domain/offload.py), which holds a
`Worker`; the serving process learns the version they made (`NewVersion`) and caches it."""

import asyncio
from dataclasses import dataclass

from sqlalchemy.orm import Session, sessionmaker

from service.domain.access import KeyRing
from service.domain.adapting import adapted
from service.domain.offload import Offload
from service.domain.quality import LiveQuality, allowed_live_support
from service.domain.readapt import Live, readapt
from service.domain.runtime import Models, NewVersion, Runtime
from service.errors import Conflict, UnknownUser
from service.settings import Settings
from service.store import queries
from service.values import Caller, Idempotency


@dataclass(frozen=True)
class Worker:
    """What an adapt process's use cases work with (service/start/worker.py makes it as the process
    starts; with no processes, the server's own objects). No models and no store where the
    processes only parse (the predict plane, which registers no one)."""

    settings: Settings
    models: Models | None
    sessions: sessionmaker[Session] | None

    def adapting(self) -> tuple[Models, sessionmaker[Session]]:
        if self.models is None or self.sessions is None:
            raise RuntimeError("this process only parses: the predict plane registers and re-adapts no one")
        return self.models, self.sessions


def register(
    worker: Worker, user_id: str, support: dict, caller: Caller, idem: Idempotency | None = None
) -> tuple[NewVersion, bool, float]:
    """A checked support set → the person's next version, stored with its audit record and
    change-feed entry in one transaction. Returns (the version, whether it is new rather than the
    one an earlier request with the same Idempotency-Key made, the adaptation's seconds).
    BadInput for a support the model cannot use; IdempotencyConflict for a key reused with
    another body."""
    models, sessions = worker.adapting()
    new, seconds = adapted(models, support)
    with sessions() as s:
        row, earlier = queries.add_embedding(s, user_id, new, caller, worker.settings.keep_versions, idem)
        if row is not None:
            return NewVersion.of(row), True, seconds
    with sessions() as s:  # a retry: the version it made, read after the commit
        row = queries.embedding_version(s, *earlier) if earlier is not None else None
        if row is None:  # deleted since the check inside the transaction
            raise UnknownUser(user_id)
        return NewVersion.of(row), False, seconds


def refuse_registration(worker: Worker, caller: Caller, user_id: str, code: str) -> None:
    """A refused registration still leaves its audit trace (where the store can take it)."""
    if worker.sessions is not None:
        with worker.sessions() as s:
            queries.record_refusal(s, caller, "adapt", user_id, code)


def new_version(worker: Worker, user_id: str, caller: Caller, live: Live | None) -> NewVersion | None:
    """Re-adaptation's part in an adapt process (service/domain/readapt.py `readapt`)."""
    models, sessions = worker.adapting()
    row = readapt(sessions, models, user_id, caller, worker.settings.keep_versions, live)
    return None if row is None else NewVersion.of(row)


class Readapting:
    """Re-adapt a person to this server's models, as a new version: from the support set of their
    newest version, or (`live_from`: this process's live books) from the rows its streams buffered
    for them, only where every row came from keys allowed to supply them. The version is served
    here at once (other processes follow through the change feed)."""

    def __init__(
        self,
        runtime: Runtime,
        keys: KeyRing,
        read_sessions: sessionmaker[Session],
        write_sessions: sessionmaker[Session],
        offload: Offload,
        min_support: int,
    ):
        self.runtime, self.keys, self.offload, self.min_support = runtime, keys, offload, min_support
        self.read_sessions, self.write_sessions = read_sessions, write_sessions

    async def __call__(self, user_id: str, caller: Caller, live_from: LiveQuality | None = None) -> NewVersion:
        """UnknownUser for nobody; Conflict when the person changed meanwhile; CannotReadapt says
        why the source cannot make a version."""
        live = None
        if live_from is not None:
            version = self.runtime.cached(user_id).embedding_version
            support, detail = await allowed_live_support(live_from, self.keys, self.write_sessions, user_id)
            live = Live(support, version, self.min_support, detail)
        new = await self.offload.run(new_version, user_id, caller, live)
        if new is None:
            if not await asyncio.get_running_loop().run_in_executor(None, self._exists, user_id):
                raise UnknownUser(user_id)
            raise Conflict(f"user {user_id!r} changed while re-adapting: try again")
        self.runtime.remember(new)
        return new

    def _exists(self, user_id: str) -> bool:
        with self.read_sessions() as s:
            return queries.get_user(s, user_id) is not None


def delete(
    sessions: sessionmaker[Session], runtime: Runtime, quality: LiveQuality, user_id: str, caller: Caller
) -> bool:
    """Remove every version and support set of the person and stop serving and scoring them here
    (other processes follow through the change feed). False for nobody."""
    with sessions() as s:
        version = queries.delete_user(s, user_id, caller)
    if version is None:
        return False
    runtime.forget(user_id, version)
    quality.forget(user_id, version)
    return True
