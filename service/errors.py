"""Typed errors, each with a message that tells the caller what to do."""

from fastapi import Request
from fastapi.responses import JSONResponse


class ServiceError(Exception):
    status = 400
    code = "error"
    headers: dict[str, str] | None = None

    def __init__(self, message: str, **detail):
        super().__init__(message)
        self.message, self.detail = message, detail

    def __reduce__(self):  # raised in a worker process, raised again in the server as it was
        return _rebuilt, (type(self), self.message, self.detail)


def _rebuilt(cls: type[ServiceError], message: str, detail: dict) -> ServiceError:
    error = Exception.__new__(cls)
    ServiceError.__init__(error, message, **detail)
    return error


class UnknownUser(ServiceError):
    status, code = 404, "unknown_user"

    def __init__(self, user_id: str):
        super().__init__(f"no embedding for user {user_id!r}: POST /adapt with a support batch first", user_id=user_id)


class BadInput(ServiceError):
    status, code = 422, "bad_input"

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}", field=field)


class InvalidBody(ServiceError):
    """A body that fails its schema, in the form of FastAPI's 422 (`validation_body`), and one
    that can travel out of a worker process."""

    status, code = 422, "bad_input"

    @classmethod
    def of(cls, errors: list[dict]) -> "InvalidBody":
        body = validation_body(errors)
        return cls(body["message"], field=body["field"], errors=body["errors"])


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


class Conflict(ServiceError):
    status, code = 409, "conflict"


class Unauthorized(ServiceError):
    status, code = 401, "unauthorized"
    headers = {"WWW-Authenticate": "Bearer"}


class Forbidden(ServiceError):
    status, code = 403, "forbidden"

    def __init__(self, roles: list[str], key_name: str, key_role: str):
        super().__init__(
            f"this route needs a key of role {' or '.join(roles)}; key {key_name!r} has role {key_role}",
            required_roles=roles,
        )


class ForeignOrigin(ServiceError):
    status, code = 403, "forbidden_origin"

    def __init__(self, origin: str):
        super().__init__(
            f"a page of {origin[:100]!r} may not open this stream: add the origin to FASTADAPT_STREAM_ORIGINS"
        )


class UnsupportedMediaType(ServiceError):
    status, code = 415, "unsupported_media_type"

    def __init__(self, got: str):
        super().__init__(f"the body must be JSON: send content-type application/json (got {got or 'none'!r})")


class IdempotencyConflict(ServiceError):
    status, code = 409, "idempotency_conflict"

    def __init__(self, key: str):
        super().__init__(f"Idempotency-Key {key!r} was used before with another body: use a new key for a new request")


class StoreUnavailable(ServiceError):
    status, code = 503, "store_unavailable"

    def __init__(self):
        super().__init__("the database cannot be reached; nothing was stored: retry later")


DESCRIPTIONS = {
    401: "no, unknown or revoked API key",
    403: "a key of a role this route does not admit",
    404: "unknown user (adapt first) or no such route",
    409: "embedding from another model version, or an Idempotency-Key reused with another body",
    413: "body over the size limit",
    415: "the body is not application/json",
    422: "bad input; `field` names it",
    503: "the database cannot be reached; nothing was stored",
}


def documented(*codes: int) -> dict:
    """`responses` for routes that can answer these error statuses, all in the ErrorOut form."""
    from service.schemas import ErrorOut

    return {c: {"model": ErrorOut, "description": DESCRIPTIONS[c]} for c in codes}


def validation_body(errors: list[dict]) -> dict:
    """A 422 in the API's form from pydantic's errors: the first one names the field; the input
    itself is never echoed."""
    first = errors[0]
    loc = first["loc"][1:] if first["loc"][:1] in (("body",), ("query",), ("path",), ("header",)) else first["loc"]
    field = ".".join(str(p) for p in loc) or "body"  # a body that is not JSON at all has no location
    from fastapi.encoders import jsonable_encoder

    clean = [{k: v for k, v in e.items() if k != "input"} for e in errors]
    return {
        "error": "bad_input",
        "field": field,
        "message": f"{field}: {first['msg']}",
        "errors": jsonable_encoder(clean),
    }


async def handle(_request: Request, exc: ServiceError) -> JSONResponse:
    body = {"error": exc.code, "message": exc.message, **exc.detail}
    return JSONResponse(body, status_code=exc.status, headers=exc.headers)
