"""Settings, validated once at start-up (environment variables prefixed FASTADAPT_)."""

from pathlib import Path

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from models import checkpoint
from models.api import SHIPPED


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FASTADAPT_", extra="forbid")

    checkpoint: Path = Field(SHIPPED, description="checkpoint stem (NAME for NAME.safetensors + NAME.json)")
    database_url: str = Field("sqlite:///fastadapt.db", description="any SQLAlchemy URL")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    min_support: int = Field(10, ge=1, description="fewest samples /adapt accepts")
    max_support: int = Field(10_000, ge=1, description="most samples /adapt accepts")
    max_batch: int = Field(10_000, ge=1, description="most rows /predict/batch accepts")
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="larger request bodies get 413")
    torch_threads: int = Field(1, ge=1, le=64, description="torch threads for /adapt (the server has its own)")
    blas_threads: int = Field(
        1, ge=1, le=64, description="numpy BLAS threads for /predict (more wake idle threads for each lone prediction)"
    )

    access_log: bool = Field(False, description="log every request; costs /predict about a quarter of its throughput")

    @field_validator("database_url")
    @classmethod
    def _url_parses(cls, v: str) -> str:
        try:
            make_url(v)
        except ArgumentError as e:
            raise ValueError(f"not a SQLAlchemy URL: {v!r}") from e
        return v

    @field_validator("checkpoint")
    @classmethod
    def _checkpoint_exists(cls, v: Path) -> Path:
        for path in checkpoint.paths(v):
            if not path.exists():
                raise ValueError(f"checkpoint file {path} does not exist")
        return v

    @model_validator(mode="after")
    def _limits_consistent(self):
        if self.min_support > self.max_support:
            raise ValueError(f"min_support ({self.min_support}) exceeds max_support ({self.max_support})")
        return self
