"""Re-adaptation from the stored support sets: after a new checkpoint, every person gets an
embedding of the new model as a new version of theirs, while servers of the old model keep serving
the old ones (each server serves the newest embedding of its own model)."""

import sys
import time
from dataclasses import dataclass, field

from sqlalchemy.orm import Session, sessionmaker

from models.contract import INPUTS
from service.domain.adapting import new_embedding
from service.domain.runtime import Models, NewVersion
from service.store import queries
from service.store.keys import Caller
from service.store.orm import Embedding


class CannotReadapt(Exception):
    """A stored support set this model cannot take; the message says why."""


@dataclass
class ReadaptReport:
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # user id -> why
    changed: list[str] = field(default_factory=list)  # re-adapted or deleted meanwhile: run again


def readapt_row(models: Models, row: Embedding) -> queries.NewEmbedding:
    """The new model's embedding of a stored version's support set."""
    dims = models.model.dims
    if {k: row.support_dims.get(k) for k in INPUTS} != dims:
        raise CannotReadapt(f"its support has widths {row.support_dims}, the model takes {dims}")
    new = new_embedding(models, queries.unpack_support(row))
    if new is None:
        raise CannotReadapt("adaptation gave non-finite numbers for its support")
    return new


def readapt_one(
    sessions: sessionmaker[Session], models: Models, user_id: str, caller: Caller, keep_versions: int, answer=None
):
    """Re-adapt one person from the support of their newest version. Returns (row, answer(row));
    row is None when the person changed meanwhile or does not exist; raises CannotReadapt."""
    answer = answer or (lambda _row: {})
    with sessions() as s:
        row = queries.embedding_with_support(s, user_id)
    if row is None:
        return None, {}
    new = readapt_row(models, row)
    with sessions() as s:
        return queries.add_embedding(
            s, user_id, new, caller, keep_versions, answer, action="readapt", only_if_version=row.version
        )


def readapt_live(
    sessions: sessionmaker[Session],
    models: Models,
    user_id: str,
    version: int,
    support: dict,
    min_rows: int,
    caller: Caller,
    keep_versions: int,
    answer=None,
    detail: dict | None = None,
):
    """Re-adapt one person from their live rows (service/domain/quality.py `live_support`), stored
    as the new version's support set. Returns (row, answer(row)); row is None when the person is no
    longer at `version`; raises CannotReadapt with too few rows."""
    n = len(support.get("state", ()))
    if n < min_rows:
        raise CannotReadapt(f"{n} live rows in this process, {min_rows} needed: stream the person's rows first")
    new = new_embedding(models, support)
    if new is None:
        raise CannotReadapt("adaptation gave non-finite numbers for the live rows")
    with sessions() as s:
        return queries.add_embedding(
            s,
            user_id,
            new,
            caller,
            keep_versions,
            answer or (lambda _row: {}),
            action="readapt_live",
            only_if_version=version,
            detail=detail,
        )


def readapt_person(
    sessions: sessionmaker[Session],
    models: Models,
    user_id: str,
    caller: Caller,
    keep_versions: int,
    answer,
    live: dict | None = None,
    version: int | None = None,
    min_rows: int = 1,
    detail: dict | None = None,
) -> tuple[NewVersion | None, dict]:
    """POST /users/{id}/readapt's work, from the stored support (`live` None) or from live rows
    (the person at `version`): (what the cache must learn, or None; the answer). Picklable both
    ways, so an adapt process can do it."""
    if live is None:
        row, body = readapt_one(sessions, models, user_id, caller, keep_versions, answer)
    else:
        row, body = readapt_live(
            sessions, models, user_id, version, live, min_rows, caller, keep_versions, answer, detail
        )
    return (None if row is None else NewVersion.of(row)), body


def readapt_all(sessions, models: Models, caller: Caller, keep_versions: int, progress=None) -> ReadaptReport:
    """Everyone whose newest embedding is of another model (or lacks the window model's, where the
    support came with episodes). Resumable: whoever is done is skipped the next time, so a stopped
    run picks up where it was."""
    window = models.window.version if models.window is not None else None
    with sessions() as s:
        todo = queries.newest_of_others(s, models.model.version, window)
    report = ReadaptReport()
    for i, (user_id, _) in enumerate(todo):
        try:
            row, _ = readapt_one(sessions, models, user_id, caller, keep_versions)
            (report.done if row is not None else report.changed).append(user_id)
        except CannotReadapt as e:
            report.failed[user_id] = str(e)
        if progress:
            progress(i + 1, len(todo))
    return report


class ProgressBar:
    """A one-line progress bar on stderr (a line per 10 % where stderr is not a terminal)."""

    def __init__(self, what: str, out=sys.stderr):
        self.what, self.out, self.t0, self.shown = what, out, time.monotonic(), -1

    def __call__(self, done: int, total: int) -> None:
        rate = done / max(time.monotonic() - self.t0, 1e-9)
        eta = (total - done) / rate if rate else 0
        text = f"{self.what}: [{'#' * (30 * done // total):<30}] {done}/{total}, {rate:.1f}/s, {eta:.0f} s left"
        if self.out.isatty():
            self.out.write("\r" + text + ("\n" if done == total else ""))
        elif 10 * done // total > self.shown:
            self.shown = 10 * done // total
            self.out.write(text + "\n")
        self.out.flush()
