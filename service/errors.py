"""Typed errors, each with a message that tells the caller what to do."""

from fastapi import Request
from fastapi.responses import JSONResponse


class ServiceError(Exception):
    status = 400
    code = "error"

    def __init__(self, message: str, **detail):
        super().__init__(message)
        self.message, self.detail = message, detail


class UnknownUser(ServiceError):
    status, code = 404, "unknown_user"

    def __init__(self, user_id: str):
        super().__init__(f"no embedding for user {user_id!r}: POST /adapt with a support batch first", user_id=user_id)


class BadInput(ServiceError):
    status, code = 422, "bad_input"

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}", field=field)


class StaleEmbedding(ServiceError):
    status, code = 409, "stale_embedding"

    def __init__(self, user_id: str, embedding_model: str, serving_model: str):
        super().__init__(
            f"user {user_id!r} was adapted under model {embedding_model}, but this server runs model "
            f"{serving_model}: POST /adapt again to re-adapt the user",
            user_id=user_id,
            embedding_model_version=embedding_model,
            model_version=serving_model,
        )


async def handle(_request: Request, exc: ServiceError) -> JSONResponse:
    return JSONResponse({"error": exc.code, "message": exc.message, **exc.detail}, status_code=exc.status)
