"""Every query of the embedding store.

Each write is one transaction that also appends to the audit trail and to the change feed, so a
write, its record and its notice to the other processes commit together or not at all. On
PostgreSQL the writes take one advisory lock, so change sequence numbers commit in order (a reader
that has seen number n has seen every number below it).
"""

import logging
from datetime import timedelta

import numpy as np
from sqlalchemy import (
    ColumnElement,
    Connection,
    CursorResult,
    Result,
    Select,
    and_,
    bindparam,
    delete,
    func,
    or_,
    select,
    text,
)
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session, undefer

from models.contract import GROUPS, INPUTS, width_of
from service.errors import IdempotencyConflict
from service.store.keys import AUTOMATIC, check_key_name, key_hash, new_key, supply_patterns
from service.store.orm import ApiKey, AuditEvent, Change, Embedding, IdempotentAnswer, LiveBook, User, utcnow
from service.values import Caller, Idempotency, NewEmbedding

log = logging.getLogger("fastadapt.store")
_WRITE_LOCK = 7_241_001  # any constant: the advisory lock id of the store's writers
CHANNEL = "fastadapt_changes"  # PostgreSQL NOTIFY channel of the change feed


def _rowcount(result: Result) -> int:
    return result.rowcount if isinstance(result, CursorResult) else 0


def _serialize(session: Session) -> None:
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _WRITE_LOCK})


def _change(session: Session, kind: str, subject: str, version: int | None = None) -> None:
    session.add(Change(kind=kind, subject=subject, version=version))
    if session.get_bind().dialect.name == "postgresql":  # delivered to the listeners at commit
        session.execute(text("SELECT pg_notify(:channel, '')"), {"channel": CHANNEL})


def audit(session: Session, actor: str, action: str, target: str, outcome: str, detail: dict | None = None):
    session.add(AuditEvent(actor=actor, action=action, target=target, outcome=outcome, detail=detail))


def record_refusal(session: Session, caller: Caller, action: str, target: str, outcome: str) -> None:
    """A write that was refused (bad input, unknown user) still leaves its trace, where the store
    can take it: the caller gets the refusal either way."""
    try:
        with session.begin():
            audit(session, caller.name, action, target, outcome)
    except SQLAlchemyError as e:
        log.warning("audit: could not record a refused %s (%s)", action, type(e).__name__)


def stored_answer(session: Session, caller: Caller, idem: Idempotency) -> tuple[str, int] | None:
    """The (user id, version) an earlier request with this Idempotency-Key made, if any, while it
    is younger than its time to live and that version still exists; otherwise the key is new again
    (a retry after a delete must not be told of a version that GET and /predict no longer know)."""
    found = session.get(IdempotentAnswer, (caller.name, idem.key))
    if found is None:
        return None
    if found.created_at < utcnow() - timedelta(seconds=idem.ttl_s) or not _version_exists(session, found.response):
        session.delete(found)
        session.flush()
        return None
    if found.request_sha256 != idem.request_sha256:
        raise IdempotencyConflict(idem.key)
    return found.response["user_id"], found.response["version"]


def _version_exists(session: Session, answer: dict) -> bool:
    q = (
        select(Embedding.id)
        .join(User)
        .where(
            Embedding.user_id == answer.get("user_id"),
            Embedding.version == answer.get("version"),
            User.deleted_at.is_(None),
        )
    )
    return session.scalar(q) is not None


def add_embedding(
    session: Session,
    user_id: str,
    new: NewEmbedding,
    caller: Caller,
    keep_versions: int,
    idem: Idempotency | None = None,
    action: str = "adapt",
    only_if_version: int | None = None,
    detail: dict | None = None,
) -> tuple[Embedding | None, tuple[str, int] | None]:
    """Store the next version of a user's embedding with its support set, in one transaction, and
    keep at most `keep_versions` of theirs; an Idempotency-Key records the (user id, version) it
    made. Returns (row, None); or (None, (user id, version)) for a retry of an earlier request, whose
    version the caller renders after the commit (`embedding_version`); or (None, None) when
    `only_if_version` is given and the user is no longer at that version (re-adapted or deleted
    meanwhile: a re-adaptation must not bring anyone back).
    The newest version not made automatically (keys.AUTOMATIC) is kept whatever `keep_versions`
    says, so automatic re-adaptations never push out what an operator made. `detail` goes into
    the audit event."""
    for attempt in range(3):
        try:
            with session.begin():
                _serialize(session)
                if idem is not None:
                    earlier = stored_answer(session, caller, idem)
                    if earlier is not None:
                        return None, earlier
                now = utcnow()
                user = session.scalars(select(User).where(User.id == user_id).with_for_update()).one_or_none()
                if only_if_version is not None and (
                    user is None or user.deleted_at is not None or user.current_version != only_if_version
                ):
                    return None, None
                if user is None:
                    user = User(id=user_id, current_version=0, created_at=now)
                    session.add(user)
                elif user.deleted_at is not None:  # registered again after a delete: versions go on
                    user.created_at, user.deleted_at = now, None
                version = user.current_version + 1
                user.current_version, user.updated_at = version, now
                row = Embedding(
                    user_id=user_id,
                    version=version,
                    model_version=new.model_version,
                    vector=[float(v) for v in new.vector],
                    support_mse_before=new.support_mse_before,
                    support_mse_after=new.support_mse_after,
                    n_support=len(new.support["state"]),
                    support_dims=support_dims(new.support),
                    support=pack_support(new.support),
                    created_at=now,
                    created_by=caller.name,
                    window=new.window,
                )
                session.add(row)
                session.flush()
                made = select(func.max(Embedding.version)).where(
                    Embedding.user_id == user_id, Embedding.created_by != AUTOMATIC
                )
                keep = session.scalar(made) or 0
                session.execute(
                    delete(Embedding).where(
                        Embedding.user_id == user_id,
                        Embedding.version <= version - keep_versions,
                        Embedding.version != keep,
                    )
                )
                if idem is not None:
                    answer = {"user_id": user_id, "version": version}
                    session.add(
                        IdempotentAnswer(
                            actor=caller.name, key=idem.key, request_sha256=idem.request_sha256, response=answer
                        )
                    )
                audit(session, caller.name, action, user_id, "ok", {"version": version, **(detail or {})})
                _change(session, "embedding", user_id, version)
            return row, None
        except IntegrityError:
            # Another writer created this user, version or idempotent answer first (servers without
            # row locks on absent rows); the transaction rolled back whole, so try again on the new state.
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def embedding_version(session: Session, user_id: str, version: int) -> Embedding | None:
    """One stored version of a served person (what an idempotent retry renders)."""
    q = (
        select(Embedding)
        .join(User)
        .where(Embedding.user_id == user_id, Embedding.version == version, User.deleted_at.is_(None))
    )
    return session.scalars(q).one_or_none()


def newest_of_others(session: Session, model_version: str, window_version: str | None = None) -> list[tuple[str, int]]:
    """(user id, version) of every live user whose newest embedding is of another model, or, where a
    window model is given, was registered with episodes and lacks that model's embedding: whom a
    re-adaptation to these models still has to do."""
    q = (
        select(User.id, User.current_version, Embedding.model_version, Embedding.support_dims, Embedding.window)
        .join(Embedding, (Embedding.user_id == User.id) & (Embedding.version == User.current_version))
        .where(User.deleted_at.is_(None))
        .order_by(User.id)
    )
    todo = []
    for user_id, version, model, dims, window in session.execute(q):
        no_window = (
            window_version is not None and "episode" in dims and (window or {}).get("model_version") != window_version
        )
        if model != model_version or no_window:
            todo.append((user_id, version))
    return todo


def embedding_with_support(session: Session, user_id: str) -> Embedding | None:
    """The newest version with its support set loaded (the column is deferred elsewhere)."""
    q = select(Embedding).join(User).where(User.id == user_id, User.deleted_at.is_(None))
    q = q.where(Embedding.version == User.current_version)
    return session.scalars(q.options(undefer(Embedding.support))).one_or_none()


def support_dims(s: dict[str, np.ndarray]) -> dict[str, int]:
    """The widths of a stored support set; `episode` (one column of ids) only when it came with them."""
    return {k: int(s[k].shape[1]) for k in INPUTS} | ({"episode": 1} if "episode" in s else {})


def pack_support(s: dict[str, np.ndarray]) -> bytes:
    cols = [np.asarray(s[k], np.float32) for k in GROUPS]
    if "episode" in s:  # ids within ±2^24 (the API's bound) are exact in float32
        cols.append(np.asarray(s["episode"], np.float32).reshape(-1, 1))
    return np.concatenate(cols, 1).tobytes()


def unpack_support(row: Embedding) -> dict[str, np.ndarray]:
    widths = [width_of(k, row.support_dims) for k in GROUPS] + [1] * ("episode" in row.support_dims)
    flat = np.frombuffer(row.support, np.float32).reshape(row.n_support, sum(widths))
    edges = np.cumsum([0, *widths])
    out = {k: flat[:, edges[i] : edges[i + 1]] for i, k in enumerate(GROUPS)}
    if "episode" in row.support_dims:
        out["episode"] = flat[:, -1].astype(np.int64)
    return out


def get_user(session: Session, user_id: str) -> User | None:
    user = session.get(User, user_id)
    return user if user is not None and user.deleted_at is None else None


def current_embedding(session: Session, user_id: str) -> Embedding | None:
    return session.scalars(
        select(Embedding)
        .join(User)
        .where(User.id == user_id, User.deleted_at.is_(None), Embedding.version == User.current_version)
    ).one_or_none()


def versions(session: Session, user_id: str, offset: int, limit: int) -> tuple[list[Embedding], int]:
    where = Embedding.user_id == user_id
    total = session.scalar(select(func.count()).select_from(Embedding).where(where))
    rows = session.scalars(select(Embedding).where(where).order_by(Embedding.version).offset(offset).limit(limit))
    return list(rows), int(total or 0)


def list_users(session: Session, offset: int, limit: int, q: str = "") -> tuple[list[User], int]:
    live: ColumnElement[bool] = User.deleted_at.is_(None)
    if q:
        live = live & User.id.contains(q, autoescape=True)
    total = session.scalar(select(func.count()).select_from(User).where(live))
    users = session.scalars(select(User).where(live).order_by(User.id).offset(offset).limit(limit))
    return list(users), int(total or 0)


def serving_rows(session: Session, model_version: str, user_ids: list[str] | None = None) -> list[Embedding]:
    """What a server of `model_version` holds in memory, for every live user (or those of
    `user_ids`): their newest embedding of that model, and, for a user who has none, their newest
    of any model (to say which one they have)."""
    newest = (
        select(Embedding.user_id, func.max(Embedding.version).label("v"))
        .where(Embedding.model_version == model_version)
        .group_by(Embedding.user_id)
    )
    if user_ids is not None:
        newest = newest.where(Embedding.user_id.in_(user_ids))
    ours = newest.subquery()
    live = User.deleted_at.is_(None)
    q = select(Embedding).join(User).join(ours, (ours.c.user_id == Embedding.user_id) & (ours.c.v == Embedding.version))
    rows = list(session.scalars(q.where(live)))
    have = {r.user_id for r in rows}
    latest = select(Embedding).join(User).where(Embedding.version == User.current_version, live)
    if user_ids is not None:
        latest = latest.where(User.id.in_(user_ids))
    return rows + [r for r in session.scalars(latest) if r.user_id not in have]


def _serving_of() -> Select:
    """serving_rows for a few people as one prebuilt Core statement: the change feed runs it for
    each change another process wrote, and building the ORM query anew cost its thread (and the
    interpreter lock) more than the query itself."""
    e, u, ours = Embedding.__table__, User.__table__, Embedding.__table__.alias("ours")
    newest_ours = (
        select(func.max(ours.c.version))
        .where(ours.c.user_id == e.c.user_id, ours.c.model_version == bindparam("model"))
        .scalar_subquery()
    )
    return (
        select(
            e.c.user_id, e.c.version, e.c.model_version, e.c.vector, e.c.created_at, e.c.support_mse_after, e.c.window
        )
        .join_from(e, u, u.c.id == e.c.user_id)
        .where(u.c.deleted_at.is_(None), e.c.user_id.in_(bindparam("users", expanding=True)))
        .where(or_(e.c.version == newest_ours, and_(newest_ours.is_(None), e.c.version == u.c.current_version)))
    )


SERVING_OF = _serving_of()


def serving_of(conn: Connection, model_version: str, user_ids: list[str]) -> list:
    """What serving_rows gives for `user_ids`, as rows of (user_id, version, model_version, vector,
    created_at, support_mse_after, window)."""
    return list(conn.execute(SERVING_OF, {"model": model_version, "users": user_ids}).all())


def delete_user(session: Session, user_id: str, caller: Caller) -> int | None:
    """Remove every version and support set; the user stays as a tombstone that keeps their last
    version number. Returns that number, or None for an unknown user."""
    with session.begin():
        _serialize(session)
        user = session.scalars(select(User).where(User.id == user_id).with_for_update()).one_or_none()
        if user is None or user.deleted_at is not None:
            audit(session, caller.name, "delete", user_id, "unknown_user")
            return None
        session.execute(delete(Embedding).where(Embedding.user_id == user_id))
        user.deleted_at = user.updated_at = utcnow()
        audit(session, caller.name, "delete", user_id, "ok", {"version": user.current_version})
        _change(session, "delete", user_id, user.current_version)
        return user.current_version


def summary(session: Session, days: int = 30) -> dict:
    """People, versions, adaptations per day (from the audit trail) and every current version's
    support MSE before and after."""
    people = session.scalar(select(func.count()).select_from(User).where(User.deleted_at.is_(None)))
    versions = session.scalar(select(func.count()).select_from(Embedding))
    day = func.date(AuditEvent.at)
    per_day = session.execute(
        select(day, func.count())
        .where(AuditEvent.action.in_(("adapt", "readapt")), AuditEvent.outcome == "ok")
        .group_by(day)
        .order_by(day.desc())
        .limit(days)
    ).all()
    current = session.execute(
        select(Embedding.support_mse_before, Embedding.support_mse_after)
        .join(User)
        .where(Embedding.version == User.current_version, User.deleted_at.is_(None))
    ).all()
    return {
        "people": int(people or 0),
        "versions": int(versions or 0),
        "per_day": [(str(d), int(n)) for d, n in reversed(per_day)],
        "current": current,
    }


def audit_page(session: Session, offset: int, limit: int) -> tuple[list[AuditEvent], int]:
    total = session.scalar(select(func.count()).select_from(AuditEvent))
    rows = session.scalars(select(AuditEvent).order_by(AuditEvent.id.desc()).offset(offset).limit(limit))
    return list(rows), int(total or 0)


# Keys ------------------------------------------------------------------------------------------
def active_keys(session: Session) -> dict[str, Caller]:
    rows = session.scalars(select(ApiKey).where(ApiKey.revoked_at.is_(None)))
    return {k.key_hash: Caller(k.name, k.role, supply_patterns(k.supplies)) for k in rows}


def create_key(session: Session, name: str, role: str, actor: str, supplies: str = "") -> str:
    """A new key; the secret is returned once and only its hash is stored."""
    check_key_name(name)
    supplies = ",".join(supply_patterns(supplies))
    key = new_key()
    with session.begin():
        _serialize(session)
        if session.scalar(select(ApiKey).where(ApiKey.name == name)) is not None:
            raise ValueError(f"a key named {name!r} exists already (revoked keys keep their names)")
        session.add(ApiKey(name=name, role=role, key_hash=key_hash(key), supplies=supplies))
        audit(session, actor, "key_create", name, "ok", {"role": role, "supplies": supplies})
        _change(session, "key", name)
    return key


def create_first_keys(session: Session, roles, actor: str) -> dict[str, str] | None:
    """One key per role, named after it, when the store has no key at all; None otherwise (also
    when another process made them first)."""
    try:
        with session.begin():
            _serialize(session)
            if session.scalar(select(func.count()).select_from(ApiKey)):
                return None
            keys = {role: new_key() for role in roles}
            for role, key in keys.items():
                session.add(ApiKey(name=role, role=role, key_hash=key_hash(key)))
                audit(session, actor, "key_create", role, "ok", {"role": role, "first_start": True})
                _change(session, "key", role)
        return keys
    except IntegrityError:
        return None


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))


def set_supplies(session: Session, name: str, supplies: str, actor: str) -> bool:
    """Replace whose live rows an active key may supply as a stored support ("" for nobody)."""
    supplies = ",".join(supply_patterns(supplies))
    with session.begin():
        _serialize(session)
        key = session.scalar(select(ApiKey).where(ApiKey.name == name, ApiKey.revoked_at.is_(None)))
        if key is None:
            return False
        key.supplies = supplies
        audit(session, actor, "key_supplies", name, "ok", {"supplies": supplies})
        _change(session, "key", name)
    return True


def revoke_key(session: Session, name: str, actor: str) -> bool:
    with session.begin():
        _serialize(session)
        key = session.scalar(select(ApiKey).where(ApiKey.name == name, ApiKey.revoked_at.is_(None)))
        if key is None:
            return False
        key.revoked_at = utcnow()
        audit(session, actor, "key_revoke", name, "ok", {"role": key.role})
        _change(session, "key", name)
    return True


# The change feed -------------------------------------------------------------------------------
def prune(session: Session, change_retention_s: float, idempotency_ttl_s: float, audit_days: float | None) -> int:
    """Delete change-feed entries older than the retention (never the newest), expired idempotent
    answers and, where a retention is set, old audit events, in one transaction. Pruned changes
    leave a `pruned` entry whose version is the last seq deleted: a process that had not read up to
    it has missed changes and reloads everything. Returns the changes deleted."""
    now = utcnow()
    with session.begin():
        _serialize(session)
        newest = session.scalar(select(func.max(Change.seq)))
        old = Change.at < now - timedelta(seconds=change_retention_s)
        upto = session.scalar(select(func.max(Change.seq)).where(old, Change.seq < newest)) if newest else None
        deleted = 0
        if upto is not None:
            deleted = _rowcount(session.execute(delete(Change).where(Change.seq <= upto)))
            _change(session, "pruned", "", upto)
        session.execute(
            delete(IdempotentAnswer).where(IdempotentAnswer.created_at < now - timedelta(seconds=idempotency_ttl_s))
        )
        if audit_days is not None:
            session.execute(delete(AuditEvent).where(AuditEvent.at < now - timedelta(days=audit_days)))
        session.execute(delete(LiveBook).where(LiveBook.published_at < now - timedelta(seconds=change_retention_s)))
    return deleted


def publish_book(session: Session, process: str, plane: str, people: list[dict]) -> None:
    """Replace this process's live-quality summary (no change-feed entry: readers poll it)."""
    with session.begin():
        session.execute(delete(LiveBook).where(LiveBook.process == process))
        session.add(LiveBook(process=process, plane=plane, published_at=utcnow(), people=people))


def published_books(session: Session, within_s: float) -> list[LiveBook]:
    """The summaries published in the last `within_s` seconds (a process that stopped publishing
    drops out after that)."""
    fresh = LiveBook.published_at >= utcnow() - timedelta(seconds=within_s)
    return list(session.scalars(select(LiveBook).where(fresh)))


_CHANGES_AFTER = text("SELECT seq, kind, subject, version FROM changes WHERE seq > :seq ORDER BY seq LIMIT 10000")


def changes_after(conn: Connection, seq: int) -> list:
    """The change feed's poll: (seq, kind, subject, version) after `seq`, oldest first, at most
    10,000 (one small query on a connection the feed keeps open)."""
    return list(conn.execute(_CHANGES_AFTER, {"seq": seq}).all())


def last_change(session: Session) -> int:
    return int(session.scalar(select(func.max(Change.seq))) or 0)


def schema_revision(session: Session) -> str | None:
    """The Alembic revision the database is at, or None where it has no schema (e.g. a new file)."""
    try:
        return session.execute(text("SELECT version_num FROM alembic_version")).scalar()
    except Exception:  # the table does not exist
        session.rollback()
        return None
