"""Settings, validated once at start-up (environment variables prefixed FASTADAPT_)."""

import ipaddress
import os
import warnings
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from models.files import SHIPPED, SHIPPED_HORIZON, SHIPPED_WINDOW, paths
from models.quality import QualitySettings


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _checkpoint_exists(stem: Path) -> Path:
    for path in paths(stem):
        if not path.exists():
            raise ValueError(f"checkpoint file {path} does not exist")
    return stem


# Settings renamed in this release, still read under their old names until the next one.
RENAMED = {"quality_window_s": "quality_span_s"}


class _RenamedEnv(PydanticBaseSettingsSource):
    """FASTADAPT_ variables under an old name of RENAMED, where the new name is not set."""

    def get_field_value(self, field, field_name):  # unused: __call__ reads the old names itself
        return None, field_name, False

    def __call__(self) -> dict:
        found = {}
        for old, new in RENAMED.items():
            value = os.environ.get(f"FASTADAPT_{old.upper()}")
            if value is not None:
                warnings.warn(
                    f"FASTADAPT_{old.upper()} is now FASTADAPT_{new.upper()}; the old name goes in the next release",
                    FutureWarning,
                    stacklevel=2,
                )
                found[new] = value
        return found


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FASTADAPT_", extra="forbid")

    @classmethod
    def settings_customise_sources(
        cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings
    ):
        return init_settings, env_settings, _RenamedEnv(settings_cls), dotenv_settings, file_secret_settings

    checkpoint: Path = Field(SHIPPED, description="checkpoint stem (NAME for NAME.safetensors + NAME.json)")
    window_checkpoint: str = Field(
        "auto",
        description="a second model that reads a window, answering the clients that feed it one for the "
        "people registered with episodes: a checkpoint stem, none, or auto (the shipped window model beside a "
        "one-step checkpoint, none beside one that reads a window itself)",
    )
    horizon_checkpoint: str = Field(
        "auto",
        description="the plan forecaster (models/planned.py, docs/RESULTS.md §13), answering POST /predict/horizon for "
        "the people whose answering model is the one whose vectors it reads: a checkpoint stem, none (every forecast "
        "rolls the answering model out), or auto (the shipped one where the model it reads is served)",
    )
    max_horizon: int = Field(
        100,
        ge=1,
        le=1000,
        description="most steps T of a plan on /predict/horizon and the stream (at most the plan forecaster's "
        "calibrated steps)",
    )
    max_plans: int = Field(32, ge=1, le=1024, description="most plans K of one /predict/horizon or stream message")
    max_horizon_body_bytes: int | None = Field(
        None,
        ge=1024,
        description="/predict/horizon bodies over this get 413; unset: derived from the most plans, steps and "
        "recent rows (the largest valid body with room; openapi.json states it)",
    )
    database_url: str = Field("sqlite:///fastadapt.db", description="any SQLAlchemy URL")
    plane: Literal["all", "predict", "control"] = Field(
        "all",
        description="the routes this process serves: predict (/predict, /predict/batch, the stream), control "
        "(/adapt, users, readapt, audit, the dashboard) or all; health, /model and /metrics are on every plane",
    )
    schema_wait_s: float = Field(
        30,
        ge=0,
        le=3600,
        description="the predict plane never migrates the store: it waits this long for a control plane to bring "
        "the schema to its version, then refuses to start",
    )
    plane_elsewhere_url: str | None = Field(
        None, description="where the other plane's routes are served, named in this process's 421 answers to them"
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    min_support: int = Field(10, ge=1, description="fewest samples /adapt accepts")
    max_support: int = Field(10_000, ge=1, description="most samples /adapt accepts")
    max_batch: int = Field(10_000, ge=1, description="most rows /predict/batch accepts")
    max_recent: int = Field(100, ge=1, le=10_000, description="most rows of `recent` on /predict and /predict/batch")
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="/adapt bodies over this get 413")
    max_batch_body_bytes: int = Field(8 * 1024 * 1024, ge=1024, description="/predict/batch bodies over this get 413")
    max_predict_body_bytes: int = Field(
        64 * 1024,
        ge=1024,
        description="/predict bodies (a row is under 1 KB) and those of every other route: 413 over it",
    )
    torch_threads: int = Field(1, ge=1, le=64, description="torch threads for /adapt (the server has its own)")
    adapt_processes: int = Field(
        1, ge=0, le=16, description="processes that run /adapt, off the serving interpreter (0: the server's threads)"
    )
    forecast_processes: int = Field(
        1,
        ge=0,
        le=16,
        description="processes that roll forecasts out, off the serving interpreter (0: the server's threads, where "
        "their numpy steps share its lock with the robots' requests)",
    )
    adapt_nice: int = Field(10, ge=0, le=19, description="scheduling niceness of the adapt processes")
    adapt_spare: bool = Field(
        True,
        description="keep a warm spare of the adapt processes (their memory again), which takes over at once "
        "when one dies or hangs; false: calls answer 503 until new ones have started",
    )
    adapt_deadline_s: float = Field(
        120, gt=0, le=3600, description="a task of an adapt process running past this is killed with its pool (503)"
    )
    adapt_queue_limit: int = Field(
        64, ge=1, le=10_000, description="calls waiting for the adapt processes at most; more answer 503 (busy)"
    )
    realtime_priority: int = Field(
        0,
        ge=0,
        le=99,
        description="SCHED_FIFO priority (1-99) of the thread that answers /predict and streams, for a control "
        "loop beside other work on the same cores; 0: the normal scheduler. Needs CAP_SYS_NICE. Threads and "
        "processes it starts (the adapt processes, the change feed) stay in the normal class",
    )
    blas_threads: int = Field(
        1, ge=1, le=64, description="numpy BLAS threads for /predict (more wake idle threads for each lone prediction)"
    )
    access_log: bool = Field(False, description="log every request; costs /predict about a quarter of its throughput")

    auth: bool = Field(True, description="require API keys; false is accepted only on a loopback host")
    key_file: Path | None = Field(
        None, description="where the first start writes its keys (default: beside the SQLite file, else ./)"
    )
    keep_versions: int = Field(100, ge=1, le=1_000_000, description="versions (and support sets) kept per person")
    trusted_hosts: list[str] = Field(["*"], description="Host header values accepted; '*' accepts any")
    cors_origins: list[str] = Field([], description="browser origins allowed to call the API (CORS); none by default")
    stream_origins: list[str] = Field(
        [],
        description="browser origins whose pages may open /predict/stream (besides cors_origins); an upgrade "
        "without an Origin header, as a robot's client sends, is always allowed",
    )
    db_pool_size: int = Field(5, ge=1, le=100, description="database connections each process keeps (PostgreSQL)")
    db_pool_timeout_s: float = Field(10, gt=0, le=300, description="wait for a free pooled connection, then 503")
    db_connect_timeout_s: int = Field(5, ge=1, le=300, description="give up connecting to the database after this")
    metrics: bool = Field(True, description="Prometheus metrics at /metrics and the latency histogram")
    metrics_role: Literal["open", "robot", "dashboard", "operator"] | None = Field(
        None, description="who may scrape /metrics; default: open on a loopback host, else dashboard"
    )
    log_json: bool = Field(False, description="one JSON line per request on stdout")
    shutdown_timeout_s: float = Field(10, gt=0, le=600, description="on SIGTERM, wait this long for requests in flight")
    stream_send_timeout_s: float = Field(
        2.0, gt=0, le=60, description="a stream whose answers stop draining this long is dropped"
    )
    streams_per_key: int = Field(
        16, ge=1, le=100_000, description="stream connections one API key may hold open at once; more get 429"
    )
    snapshot_interval_s: float = Field(
        2.0,
        ge=0,
        le=3600,
        description="the dashboard's snapshots of every person (map, similar) are rebuilt beside the serving loop "
        "at most this often; the previous one is served meanwhile",
    )
    map_points: int = Field(
        10_000, ge=2, le=1_000_000, description="points of the dashboard's map at most; beyond, an even sample"
    )
    stream_max_rate_hz: float = Field(
        2000, gt=0, le=1e6, description="messages a second one stream connection is answered, at most (faster waits)"
    )
    stream_max_bytes_per_s: float = Field(
        4 * 1024 * 1024,
        gt=0,
        description="bytes a second one stream connection is read, at most (faster waits): a 1 kHz loop of rows "
        "sends 64 KB a second, ten forecasts of the most plans 2.7 MB",
    )
    change_retention_s: float = Field(
        3600,
        gt=0,
        description="change-feed entries older than this are pruned; a process that has not read the "
        "feed for that long reloads everything instead",
    )
    idempotency_ttl_s: float = Field(
        86400, gt=0, description="an Idempotency-Key's answer is replayed for this long, then the key is new again"
    )
    audit_retention_days: float | None = Field(
        None, ge=0, description="audit events older than this are pruned; none: keep all"
    )
    prune_interval_s: float = Field(60, gt=0, description="how often each process prunes the store")
    sync_interval_s: float = Field(
        0.2, gt=0, le=60, description="how often the change feed is read (the backstop interval on PostgreSQL)"
    )
    live_quality: bool = Field(True, description="score each stream answer against the next row (live quality)")
    quality_span_s: float = Field(
        10.0, gt=0, le=3600, description="live quality: the rolling span of each person's scored stream rows"
    )
    quality_min_rows: int = Field(200, ge=1, description="live quality: fewer rows in the span give no verdict")
    drift_slice_s: float = Field(
        0.5, gt=0, le=60, description="the drift tests read each person's scored rows in slices this long ..."
    )
    drift_learn_s: float = Field(
        10.0, gt=0, le=3600, description="... learn the person's in-control level over their first seconds ..."
    )
    drift_k: float = Field(1.0, ge=0, le=10, description="... and add (slice − level) / SD − this to a CUSUM ...")
    drift_h: float = Field(10.0, gt=0, le=1000, description="... which signals at this sum (docs/OPERATIONS.md)")
    live_buffer_rows: int = Field(
        2000, ge=0, le=100_000, description="the most recent stream rows kept per person for readapt from live rows"
    )
    live_retention_s: float = Field(
        600,
        gt=0,
        le=86_400 * 30,
        description="a person's live book and rows go once their streams idled this long",
    )
    live_process_rows: int = Field(
        500_000,
        ge=0,
        le=100_000_000,
        description="rows all live buffers of a process hold (the idlest go first)",
    )
    live_implausible_factor: float = Field(
        100.0, gt=1, description="a streamed row whose φ = 0 error is this × the support MSE or more is never buffered"
    )
    quality_publish_s: float = Field(
        2.0, ge=0, le=3600, description="each process publishes its live-quality summary this often (0: never)"
    )
    quality_publish_people: int = Field(
        500, ge=1, le=100_000, description="reports in a published summary at most (in drift first, then the newest)"
    )
    online: bool = Field(
        True,
        description="each stream connection adapts the person's output layer to the rows it sends (models/online.py; "
        "docs/RESULTS.md §14); a calibrated model's regions are answered either way",
    )
    online_store_s: float = Field(
        30.0,
        gt=0,
        le=86400,
        description="a stream's online state becomes a new version of the person at most this often and when the "
        "connection closes, where its key may supply the person and this process writes (not on the predict plane)",
    )
    auto_readapt: bool = Field(False, description="re-adapt a person from their live rows when they enter drift")
    auto_readapt_interval_s: float = Field(
        300, gt=0, description="automatic re-adaptations of one person at most once per this many seconds"
    )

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
        return _checkpoint_exists(v)

    @field_validator("window_checkpoint", "horizon_checkpoint")
    @classmethod
    def _checkpoint_or_keyword_exists(cls, v: str) -> str:
        if v not in ("auto", "none"):
            _checkpoint_exists(Path(v))
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if self.min_support > self.max_support:
            raise ValueError(f"min_support ({self.min_support}) exceeds max_support ({self.max_support})")
        if not self.auth and not is_loopback(self.host):
            raise ValueError(f"auth can be turned off only on a loopback host, not {self.host!r}")
        return self

    def resolved_window_checkpoint(self, primary_window: int) -> Path | None:
        """The window model's stem, or None to serve the checkpoint alone."""
        if self.window_checkpoint == "none":
            return None
        if self.window_checkpoint == "auto":
            return SHIPPED_WINDOW if primary_window == 1 else None
        return Path(self.window_checkpoint)

    def resolved_horizon_checkpoint(self) -> Path | None:
        """The horizon model's stem, or None (auto: the shipped one; start.py serves it only beside its base)."""
        if self.horizon_checkpoint == "none":
            return None
        if self.horizon_checkpoint == "auto":
            return SHIPPED_HORIZON if all(p.exists() for p in paths(SHIPPED_HORIZON)) else None
        return Path(self.horizon_checkpoint)

    def quality(self) -> QualitySettings:
        return QualitySettings(
            span_s=self.quality_span_s,
            min_rows=self.quality_min_rows,
            slice_s=self.drift_slice_s,
            learn_s=self.drift_learn_s,
            cusum_k=self.drift_k,
            cusum_h=self.drift_h,
            buffer_rows=self.live_buffer_rows,
            retention_s=self.live_retention_s,
            process_rows=self.live_process_rows,
            implausible_factor=self.live_implausible_factor,
        )

    def resolved_metrics_role(self) -> str | None:
        """None when /metrics is open."""
        role = self.metrics_role or ("open" if is_loopback(self.host) else "dashboard")
        return None if role == "open" else role

    def resolved_key_file(self) -> Path:
        if self.key_file is not None:
            return self.key_file
        url = make_url(self.database_url)
        if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
            db = Path(url.database)
            return db.with_name(db.stem + ".keys.json")
        return Path("fastadapt.keys.json")
