"""Request and response bodies (the API contract). Arrays are raw units, rows of floats."""

from datetime import datetime

from pydantic import BaseModel, Field

UserId = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.@-]+$", examples=["alice"])


class Support(BaseModel):
    state: list[list[float]]
    robot: list[list[float]]
    human: list[list[float]]
    next_human: list[list[float]]


class AdaptRequest(BaseModel):
    user_id: str = UserId
    support: Support


class EmbeddingOut(BaseModel):
    user_id: str
    embedding: list[float]
    version: int
    model_version: str
    support_mse_before: float = Field(description="support MSE of the population prediction (φ = 0)")
    support_mse_after: float = Field(description="support MSE with the adapted embedding")
    n_support: int
    created_at: datetime


class PredictRequest(BaseModel):
    user_id: str = UserId
    state: list[float]
    robot: list[float]
    human: list[float]


class PredictResponse(BaseModel):
    next_human: list[float]
    embedding_version: int
    model_version: str


class PredictBatchRequest(BaseModel):
    user_id: str = UserId
    state: list[list[float]]
    robot: list[list[float]]
    human: list[list[float]]


class PredictBatchResponse(BaseModel):
    next_human: list[list[float]]
    embedding_version: int
    model_version: str


class UserSummary(BaseModel):
    user_id: str
    current_version: int
    created_at: datetime
    updated_at: datetime


class UserPage(BaseModel):
    users: list[UserSummary]
    total: int
    offset: int
    limit: int


class UserDetail(UserSummary):
    current: EmbeddingOut


class History(BaseModel):
    user_id: str
    embeddings: list[EmbeddingOut]


class ModelInfo(BaseModel):
    model_version: str
    method: str
    dims: dict[str, int]
    embedding_dim: int
    adaptation: dict
    target: str
    training: dict
