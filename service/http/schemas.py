"""Request and response bodies (the API contract). Arrays are raw units, rows of numbers.

Numbers are strict (a string or a boolean is not a number) and finite; unknown keys are refused.
Widths, row counts and ranges come from the model and the settings: service/http/inputs.py checks them
and writes them into the OpenAPI document.
"""

import re
from datetime import datetime
from typing import Annotated, Literal

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field

# 1 to 128 of A-Z a-z 0-9 _ . @ -, not only dots: `.` and `..` would be misrouted by any proxy
# that normalizes /users/{id} paths.
USER_ID_PATTERN = r"^[A-Za-z0-9_.@-]*[A-Za-z0-9_@-][A-Za-z0-9_.@-]*$"
# Python's `$` also matches before a final newline: every check in Python matches the whole id.
_USER_ID = re.compile(USER_ID_PATTERN.strip("^$"))
USER_ID_RULE = "1 to 128 of A-Z a-z 0-9 _ . @ -, not only dots"


def is_user_id(s: str) -> bool:
    return len(s) <= 128 and _USER_ID.fullmatch(s) is not None


UserId = Field(min_length=1, max_length=128, pattern=USER_ID_PATTERN, examples=["alice"])
# The same rule for the id in a route's path (/users/{user_id}...).
UserIdPath = Annotated[str, Path(min_length=1, max_length=128, pattern=USER_ID_PATTERN, examples=["alice"])]
Num = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# fail_fast: a list of a million wrong items is one error, not a million (they cost ~6 µs each).
Row = Annotated[list[Num], Field(fail_fast=True)]
Rows = Annotated[list[Row], Field(fail_fast=True)]
EpisodeId = Annotated[int, Field(strict=True, ge=-(2**24), le=2**24)]


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Support(Body):
    state: Rows
    robot: Rows
    human: Rows
    next_human: Rows
    episode: Annotated[list[EpisodeId], Field(fail_fast=True)] | None = Field(
        None,
        description="an id per row, rows in time order; a new id starts a new episode, so no window reaches across. "
        "Read by a model with a window (GET /model `window` > 1; without it the rows are one episode) and "
        "by the window model beside a one-step one (GET /model `window_model`): only a support with it gets that "
        "model's embedding too. A one-step model alone ignores it.",
    )


class Recent(Body):
    """The steps before this one, oldest first, for a model that reads a window."""

    state: Rows
    robot: Rows
    human: Rows


RECENT = Field(
    None,
    description="the rows before the first one asked about, oldest first, of the same episode (no rows, each "
    "list `[]`, at its start). A model with a window H (GET /model `window`, or `window_model` "
    "beside a one-step model, which answers a request that sends them for a person registered with "
    "episodes) reads the last H - 1; with fewer the window repeats the oldest row it has, as in training. "
    "A one-step model alone ignores them.",
)


class AdaptRequest(Body):
    user_id: str = UserId
    support: Support


class WindowEmbeddingOut(BaseModel):
    """The same support set's embedding under the window model (GET /model `window_model`)."""

    model_version: str
    embedding: list[float]
    support_mse_before: float
    support_mse_after: float
    online_rows: int | None = Field(
        None,
        description="the rows its stored online state learned from (the support's at registration, then each "
        "stream's that stored it; docs/OPERATIONS.md, 'Online adaptation'); null: none stored",
    )


class EmbeddingOut(BaseModel):
    user_id: str
    embedding: list[float]
    version: int
    model_version: str
    support_mse_before: float = Field(description="support MSE of the population prediction (φ = 0)")
    support_mse_after: float = Field(description="support MSE with the adapted embedding")
    n_support: int
    created_at: datetime
    created_by: str | None = Field(description="the name of the API key that made this version")
    window: WindowEmbeddingOut | None = Field(
        None,
        description="where a window model is served beside the model and the support came with `episode`: its "
        "embedding, which answers this version's stream and the requests that send `recent`",
    )


class PredictRequest(Body):
    user_id: str = UserId
    state: Row
    robot: Row
    human: Row
    recent: Recent | None = RECENT


MAX_GAIN = 1e6
# The most any setting admits (FASTADAPT_MAX_HORIZON, FASTADAPT_MAX_PLANS): a longer list stops at its
# bound before its items are read; the served limits, lower, are checked after (inputs.py).
MOST_STEPS, MOST_PLANS = 1000, 1024
Gain = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=MAX_GAIN)]


class Gains(Body):
    """The robot's spring-damper toward the reference (in the units of the data: N/m, N s/m and N
    for the air-hockey handle): force = clip(stiffness·(reference − hand) − damping·velocity)."""

    stiffness: Gain
    damping: Gain
    force_limit: Gain = Field(description="the force's norm is saturated here (0: no force)")


class Plan(Body):
    """The guidance the robot plans from now on: where it will pull the hand at each step."""

    reference: Rows = Field(
        max_length=MOST_STEPS,
        description="T rows of the human width, in its units: the reference at this step and each of the next T - 1. "
        "The plan forecaster reads every row, `reference[0]` included; a one-step model rolled out reads `robot` "
        "for step 0 and recomputes the force of each later step from the plan and its forecast hand",
    )
    gains: Gains


class PredictHorizonRequest(PredictRequest):
    """Where the hand will be over the next T steps under a plan, or under each of K plans."""

    plan: Plan | None = Field(None, description="one plan; answered as T rows (send this or `plans`)")
    plans: Annotated[list[Plan], Field(fail_fast=True, max_length=MOST_PLANS)] | None = Field(
        None, description="K plans of one length T from the same present; answered as K lists of T rows"
    )


class PredictHorizonResponse(BaseModel):
    positions: list[list[float]] | list[list[list[float]]] = Field(
        description="the hand at t+1 … t+T in the units of `human` (handle metres for the shipped models), inside "
        "the walls of the forecaster's training: T rows for `plan`, K lists of T rows for `plans`"
    )
    velocities: list[list[float]] | list[list[list[float]]] = Field(
        description="its velocity over each step ((position − previous position) / dt), shaped like positions"
    )
    region: "ForecastRegion | None" = Field(
        description="how sure the forecast is at each step; null where the model that forecast is not calibrated "
        "(a one-step model rolled out)"
    )
    embedding_version: int
    model_version: str = Field(
        description="the model that forecast: the plan forecaster (GET /model `horizon.model`), or the person's "
        "answering model rolled out"
    )


class ForecastRegion(BaseModel):
    """The hand at step k lies within `radius[k]` of `positions[k]` (a disc, the units of `human`) with
    probability `level`, under every plan: calibrated on people the forecaster was not trained on
    (docs/RESULTS.md §13), scaled by the person's own one-step error at registration."""

    level: float
    radius: list[float] = Field(description="T radii, one a step")


class StreamRow(Body):
    """One text message of /predict/stream (with `plan` or `plans`, also a forecast)."""

    state: Row
    robot: Row
    human: Row
    plan: Plan | None = None
    plans: Annotated[list[Plan], Field(fail_fast=True, max_length=MOST_PLANS)] | None = None


class Region(BaseModel):
    """How sure a prediction is: the next position lies within `radius` (raw units, a disc around
    `next_human`) with probability `level`, calibrated on people the model was not trained on and,
    on the stream, kept calibrated online on the person's own errors (docs/OPERATIONS.md, "Regions")."""

    level: float = Field(description="the share of next positions the disc covers, e.g. 0.9")
    radius: float = Field(description="the disc's radius around next_human, in the position's raw units")


REGION = Field(description="null where the answering model has no calibration (GET /model `calibration`)")


class PredictResponse(BaseModel):
    next_human: list[float]
    embedding_version: int
    model_version: str
    region: Region | None = REGION


class PredictBatchRequest(Body):
    """With a window model the rows are consecutive steps of one episode: each row's window is
    read from the rows before it (and from `recent`)."""

    user_id: str = UserId
    state: Rows
    robot: Rows
    human: Rows
    recent: Recent | None = RECENT


class PredictBatchResponse(BaseModel):
    next_human: list[list[float]]
    embedding_version: int
    model_version: str
    region: Region | None = Field(
        description="one region for every row (its radius is the person's); " + REGION.description
    )


class UserSummary(BaseModel):
    user_id: str
    current_version: int
    created_at: datetime
    updated_at: datetime


class Page(BaseModel):
    total: int
    offset: int
    limit: int


class UserPage(Page):
    users: list[UserSummary]


class UserDetail(UserSummary):
    current: EmbeddingOut


class Versions(Page):
    """A page of a user's versions, oldest first; `total` counts the versions kept."""

    user_id: str
    embeddings: list[EmbeddingOut]


class AuditEventOut(BaseModel):
    id: int
    at: datetime
    actor: str = Field(description="the API key's name (cli:USER for the command line)")
    action: str
    target: str
    outcome: str
    detail: dict | None


class AuditPage(Page):
    """Newest first."""

    events: list[AuditEventOut]


PERSONAL = Field(
    description="what a person's stored vector is: `embedding`, the model's φ; `bias`, an offset of the bias of "
    "its integrating layer 2 (a model without φ, such as Reptile's weights)"
)


CALIBRATION = Field(
    None,
    description="its regions' calibration on people it was not trained on (`fastadapt calibrate`): level, the "
    "quantiles and where they were measured; null: its answers carry no region and its streams no online adaptation",
)


class WindowModelInfo(BaseModel):
    model_version: str
    method: str
    window: int = Field(description="steps of each input block one prediction reads")
    personal: Literal["embedding", "bias"] = PERSONAL
    embedding_dim: int = Field(description="floats in a person's stored vector of this model (`window`)")
    training: dict
    calibration: dict | None = CALIBRATION


class ModelInfo(BaseModel):
    model_version: str
    method: str
    dims: dict[str, int]
    embedding_dim: int = Field(description="floats in a person's stored vector (`embedding`)")
    personal: Literal["embedding", "bias"] = PERSONAL
    window: int = Field(description="steps of each input block one prediction reads (1: the current row only)")
    adaptation: dict
    target: str
    input_bounds: dict[str, float] = Field(
        description="each group's values must lie within ± this bound: |mean| + 1000 sd of the model's normalization"
    )
    training: dict
    calibration: dict | None = CALIBRATION
    online: bool = Field(description="whether streams adapt online (FASTADAPT_ONLINE and a calibrated model)")
    window_model: WindowModelInfo | None = Field(
        description="the model that reads a window served beside this one (FASTADAPT_WINDOW_CHECKPOINT): it "
        "answers a stream, and a /predict or /predict/batch that sends `recent`, for a person whose version holds "
        "its embedding (registered with `support.episode`); null where none is served"
    )
    horizon: "HorizonInfo | None" = Field(
        description="POST /predict/horizon on this server; null where no model here says how its state follows the hand"
    )


class HorizonInfo(BaseModel):
    max_horizon: int = Field(description="most steps T of a plan (FASTADAPT_MAX_HORIZON, at most the forecaster's)")
    max_plans: int = Field(description="most plans K of one request (FASTADAPT_MAX_PLANS)")
    max_gains: list[float] = Field(
        description="the highest stiffness, damping and force_limit a plan may have (the plan forecaster's training)"
    )
    dt: float = Field(description="seconds a step")
    model: "ForecasterInfo | None" = Field(
        description="the plan forecaster (FASTADAPT_HORIZON_CHECKPOINT), answering the people whose answering "
        "model is `base_model_version`; null where every forecast rolls the answering model out"
    )
    base_model_version: str | None


class ForecasterInfo(BaseModel):
    model_version: str
    method: str
    window: int = Field(description="rows up to now it reads (the row and `recent`)")
    horizon: int = Field(description="steps it answers at once; a longer plan goes on from its own forecast")
    walls: list[list[float]] = Field(
        description="the lowest and highest hand of its training, per column: a forecast stays inside (the walls)"
    )
    regions: dict | None = Field(description="its calibration: the quantiles of each step and where they come from")
    training: dict


class SignalOut(BaseModel):
    signal: bool = Field(description="the change test signals (its CUSUM reached h and has not come back to 0)")
    cusum: float | None = Field(description="the CUSUM now, in learned SDs; None while the level is learned")
    level: float | None = Field(description="the in-control level learned from the person's first live seconds (log)")
    h: float


class DriftOut(BaseModel):
    state: Literal["no_data", "warming_up", "ok", "drift"] = Field(
        description="no_data: no stream row scored yet; warming_up: the in-control level is still being learned, or "
        "fewer than FASTADAPT_QUALITY_MIN_ROWS in the span; drift: readapt_helps signals"
    )
    for_s: float | None = Field(description="seconds in the current state (ok or drift)")
    readapt_helps: SignalOut = Field(
        description="re-adapting would help: the CUSUM of log(live MSE ÷ the φ = 0 MSE of the same rows)"
    )
    error_rose: SignalOut = Field(description="the error rose, whatever the cause: the CUSUM of log live MSE")


class RegionLiveOut(BaseModel):
    """The regions the person's streams answered over the span, against the positions that followed."""

    level: float = Field(description="the coverage they were made for")
    coverage: float = Field(description="the share that held the next position")
    mean_radius: float = Field(description="their mean radius, raw units")
    rows: int


class ApartOut(BaseModel):
    """The live error of a key that may not supply the person, scored apart from their own."""

    live_mse: float | None
    live_mse_population: float | None
    rows_in_span: int
    rows_scored: int = Field(description="rows of this key scored under this version in this process")


class QualityOut(BaseModel):
    """A person's live prediction error on the streams this process answers, in the paper's metric
    (normalized position MSE), under their current embedding version."""

    user_id: str
    embedding_version: int
    support_mse: float = Field(
        description="the version's MSE on its own support set, stored at adaptation (of the embedding its streams are "
        "answered with: the window model's where the person has one)"
    )
    live_mse: float | None = Field(description="over the window: each answer against the position that followed")
    live_mse_population: float | None = Field(description="the same rows predicted with φ = 0")
    live_gain: float | None = Field(description="1 − live_mse / live_mse_population")
    rows_in_span: int
    rows_scored: int = Field(description="rows scored under this version in this process")
    scored_for_s: float | None = Field(description="seconds since the first of them")
    drift: DriftOut
    span_s: float
    buffered_rows: int = Field(description="recent rows kept for POST /users/{id}/readapt with source live")
    buffered_by: dict[str, int] = Field(description="those rows by the name of the key that streamed them")
    idle_s: float | None = Field(None, description="seconds since that process last scored the person's rows")
    books: int | None = Field(None, description="processes holding a book of the person (GET /users/{id}/quality)")
    refused_implausible: dict[str, int] = Field(
        description="rows never kept, by key: their φ = 0 error was FASTADAPT_LIVE_IMPLAUSIBLE_FACTOR × the support "
        "MSE or more"
    )
    process: dict = Field(description="the process that answered (pid, plane): each process scores its own streams")
    region: RegionLiveOut | None = Field(None, description="null before a stream answered a region in the span")
    live_apart: dict[str, ApartOut] = Field(
        default_factory=dict,
        description="by key name, the streams of keys that may not supply the person (keys supplies): scored apart, "
        "never in live_mse, the drift test, the buffered rows or the region",
    )


class QualityPage(Page):
    """A page of the people this process has scored and still serves: those in drift first, then the
    most recently scored."""

    people: list[QualityOut]
    total: int = Field(description="people with a book in this process or in a fresh summary of another")
    process: dict


class ReadaptRequest(Body):
    source: Literal["stored", "live"] = Field(
        "stored",
        description="stored: the support set of the newest version; live: the rows this process's streams "
        "buffered for the person (those since drift began, if in drift)",
    )


class ErrorOut(BaseModel):
    """Every error: a code to branch on and a message that says what to do; some carry more fields
    (`field` for bad input, both versions for a stale embedding, `required_roles` for 403)."""

    model_config = ConfigDict(extra="allow")
    error: str
    message: str


class ProtocolErrorOut(BaseModel):
    """An error of the Open Inference Protocol's routes (/v2): `error` is the message, as the
    protocol has it; `code` and the other fields are ErrorOut's."""

    model_config = ConfigDict(extra="allow")
    error: str
    code: str


class MapPoint(BaseModel):
    user_id: str
    x: float
    y: float


class EmbeddingMapOut(BaseModel):
    """The served people's embeddings projected on their first two principal components: every
    person, or an even sample of FASTADAPT_MAP_POINTS of them where more are served."""

    model_version: str
    people: int = Field(description="people served (the points may be a sample of them)")
    explained_variance: list[float] = Field(description="of each of the two components, as a fraction")
    points: list[MapPoint]


class Neighbour(BaseModel):
    user_id: str
    distance: float = Field(description="Euclidean distance in embedding space")


class SimilarOut(BaseModel):
    user_id: str
    similar: list[Neighbour]
    snapshot_age_s: float = Field(
        description="the age of the embedding-space snapshot the neighbours come from (FASTADAPT_SNAPSHOT_INTERVAL_S): "
        "people registered since are not among them yet; the person asked about is found by their vector as served"
    )


class AdaptationReport(BaseModel):
    version: int
    model_version: str
    support_mse_before: float
    support_mse_after: float
    gain: float = Field(description="1 - after / before: how much adaptation improved on φ = 0")
    n_support: int
    created_by: str | None
    created_at: datetime


class ReportsOut(Page):
    user_id: str
    reports: list[AdaptationReport]


class DayCount(BaseModel):
    day: str
    adaptations: int


class SummaryOut(BaseModel):
    model_version: str
    people: int
    versions: int
    adaptations_per_day: list[DayCount] = Field(description="the last 30 days with any, oldest first")
    median_gain: float | None = Field(description="median over people of their current version's gain")
