"""The embedding store's tables. Alembic migrations (migrations/) create and evolve them."""

from datetime import UTC, datetime

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, LargeBinary, String, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class User(Base):
    __tablename__ = "users"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    current_version: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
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
    support: Mapped[bytes] = mapped_column(LargeBinary)  # float32 rows: state | robot | human | next_human
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    user: Mapped[User] = relationship(back_populates="embeddings")
