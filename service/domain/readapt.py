"""Re-adaptation's core, wherever it runs: a person's new version from their stored support or from
live rows (`readapt`; the server's use case around it is service/domain/users.py `Readapting`),
and everyone's after a new checkpoint (`readapt_all`, the CLI's), while servers of the old model
keep serving the old ones (each server serves the newest embedding of its own model)."""

import sys
import time
from dataclasses import dataclass, field

from sqlalchemy.orm import Session, sessionmaker

from models.contract import INPUTS
from service.domain.adapting import new_embedding
from service.domain.runtime import Models
from service.errors import CannotReadapt
from service.store import queries
from service.store.orm import Embedding
from service.values import Caller, NewEmbedding


@dataclass
class ReadaptReport:
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # user id -> why
    changed: list[str] = field(default_factory=list)  # re-adapted or deleted meanwhile: run again


def readapt_row(models: Models, row: Embedding) -> NewEmbedding:
    """The new model's embedding of a stored version's support set."""
    dims = models.model.dims
    if {k: row.support_dims.get(k) for k in INPUTS} != dims:
        raise CannotReadapt(row.user_id, f"its support has widths {row.support_dims}, the model takes {dims}")
    new = new_embedding(models, queries.unpack_support(row))
    if new is None:
        raise CannotReadapt(row.user_id, "adaptation gave non-finite numbers for its support")
    return new


@dataclass(frozen=True)
class Live:
    """Re-adapt from live rows (service/domain/quality.py `allowed_live_support`) of a person at
    `version`; the rows become the new version's support set. `detail` goes to its audit event."""

    support: dict
    version: int
    min_rows: int = 1
    detail: dict | None = None


STORED = None  # re-adapt from the support set of the person's newest version


def readapt(
    sessions: sessionmaker[Session],
    models: Models,
    user_id: str,
    caller: Caller,
    keep_versions: int,
    source: Live | None = STORED,
) -> Embedding | None:
    """The one re-adaptation: a new version of the person under `models`, from their stored support
    (`STORED`) or from live rows (`Live`). None when the person does not exist or changed meanwhile
    (a re-adaptation never brings anyone back); CannotReadapt says why it cannot be done."""
    if source is STORED:
        with sessions() as s:
            row = queries.embedding_with_support(s, user_id)
        if row is None:
            return None
        new, version, action, detail = readapt_row(models, row), row.version, "readapt", None
    else:
        n = len(source.support.get("state", ()))
        if n < source.min_rows:
            raise CannotReadapt(
                user_id, f"{n} live rows in this process, {source.min_rows} needed: stream the person's rows first"
            )
        made = new_embedding(models, source.support)
        if made is None:
            raise CannotReadapt(user_id, "adaptation gave non-finite numbers for the live rows")
        new, version, action, detail = made, source.version, "readapt_live", source.detail
    with sessions() as s:
        row, _ = queries.add_embedding(
            s, user_id, new, caller, keep_versions, action=action, only_if_version=version, detail=detail
        )
    return row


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
            row = readapt(sessions, models, user_id, caller, keep_versions)
            (report.done if row is not None else report.changed).append(user_id)
        except CannotReadapt as e:
            report.failed[user_id] = e.reason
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
