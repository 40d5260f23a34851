"""The embedding store's tables. Alembic migrations (migrations/) create and evolve them."""

from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC on the way out on every engine (SQLite keeps no zone: it hands back naive
    datetimes, which would not serialize as RFC 3339)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        return value.astimezone(UTC) if value is not None else None

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    type_annotation_map = {datetime: UTCDateTime}


class User(Base):
    """A person. A deleted person stays as a tombstone (deleted_at set, no embeddings) so that their
    version numbers never restart: a cache keyed on (user, version) can then never confuse two
    different embeddings."""

    __tablename__ = "users"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    current_version: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(default=None)
    embeddings: Mapped[list["Embedding"]] = relationship(
        back_populates="user", cascade="all, delete-orphan", passive_deletes=True, order_by="Embedding.version"
    )


class Embedding(Base):
    """One adaptation of one user: the embedding, its report, and the support set it came from
    (kept so the embedding can be recomputed after a retrain)."""

    __tablename__ = "embeddings"
    __table_args__ = (UniqueConstraint("user_id", "version", name="uq_embeddings_user_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    user_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    model_version: Mapped[str] = mapped_column(String(64))
    vector: Mapped[list[float]] = mapped_column(JSON)
    support_mse_before: Mapped[float] = mapped_column(Float)
    support_mse_after: Mapped[float] = mapped_column(Float)
    n_support: Mapped[int] = mapped_column(Integer)
    support_dims: Mapped[dict] = mapped_column(JSON)  # {"state": ds, "robot": dr, "human": dh}
    # float32 rows state | robot | human | next_human; deferred: only re-adaptation reads it
    support: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    created_by: Mapped[str | None] = mapped_column(String(64), default=None)  # the API key's name
    # The window model's embedding of the same support, where a server serves one and the support
    # came with episodes: {model_version, vector, support_mse_before, support_mse_after}.
    window: Mapped[dict | None] = mapped_column(JSON, default=None)

    user: Mapped[User] = relationship(back_populates="embeddings")


class ApiKey(Base):
    """An API key: only its SHA-256 is stored (the key is 256 random bits, so no slow hash is needed)."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    # Whose live rows this key may turn into a stored support: comma-separated ids and `prefix*` cells.
    supplies: Mapped[str] = mapped_column(String(1024), default="", server_default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


class AuditEvent(Base):
    """Who did which write, to whom, when, and how it ended."""

    __tablename__ = "audit_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(default=utcnow)
    actor: Mapped[str] = mapped_column(String(64))  # a key's name, or "cli:<user>" for the command line
    action: Mapped[str] = mapped_column(String(32))  # adapt, delete, readapt, key_create, key_revoke
    target: Mapped[str] = mapped_column(String(128))  # a user id or a key's name
    outcome: Mapped[str] = mapped_column(String(32))  # ok, or the error code the caller got
    detail: Mapped[dict | None] = mapped_column(JSON, default=None)


class IdempotentAnswer(Base):
    """The (user id, version) an /adapt with an Idempotency-Key made, so a retry gets that answer again."""

    __tablename__ = "idempotent_answers"

    actor: Mapped[str] = mapped_column(String(64), primary_key=True)
    key: Mapped[str] = mapped_column(String(128), primary_key=True)
    request_sha256: Mapped[str] = mapped_column(String(64))
    response: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class LiveBook(Base):
    """A process's live-quality summary (its people's reports, bounded), replaced every few seconds
    so that every plane's quality routes show what any process's streams scored."""

    __tablename__ = "live_books"

    process: Mapped[str] = mapped_column(String(128), primary_key=True)  # host:pid:start
    plane: Mapped[str] = mapped_column(String(16))
    published_at: Mapped[datetime] = mapped_column(default=utcnow)
    people: Mapped[list] = mapped_column(JSON)


class Change(Base):
    """The change feed: one row per write that a process's cache must follow, in commit order."""

    __tablename__ = "changes"
    __table_args__ = {"sqlite_autoincrement": True}  # a sequence number is never reused

    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(16))  # embedding, delete, key
    subject: Mapped[str] = mapped_column(String(128))  # a user id or a key's name
    version: Mapped[int | None] = mapped_column(Integer, default=None)
    at: Mapped[datetime] = mapped_column(default=utcnow)
