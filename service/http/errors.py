"""Every error answer of the API, in one place: the status of each typed error (service/errors.py),
the errors of HTTP itself, and the one body they all have: {error, message, ...details}; under
/v2, the Open Inference Protocol's own: {error: the message, code, ...details}."""

from collections.abc import Mapping

from fastapi import Request
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse, Response

from service import errors
from service.errors import InvalidBody, ServiceError

STATUS: dict[type[ServiceError], int] = {
    errors.BadInput: 422,
    errors.InvalidBody: 422,
    errors.Unauthorized: 401,
    errors.Forbidden: 403,
    errors.ForeignOrigin: 403,
    errors.UnknownUser: 404,
    errors.NotFound: 404,
    errors.MethodNotAllowed: 405,
    errors.StaleEmbedding: 409,
    errors.Conflict: 409,
    errors.IdempotencyConflict: 409,
    errors.BodyTooLarge: 413,
    errors.UnsupportedMediaType: 415,
    errors.WrongPlane: 421,
    errors.Internal: 500,
    errors.NoForecasts: 501,
    errors.StoreUnavailable: 503,
    errors.Restarting: 503,
    errors.Busy: 503,
    errors.TooManyStreams: 429,
}
PROTOCOL_PREFIX = "/v2"  # the Open Inference Protocol's routes (service/http/routes/oip.py)
_RETRY = {"Retry-After": str(errors.RETRY_AFTER_S)}
HEADERS: dict[type[ServiceError], dict[str, str]] = {
    errors.Unauthorized: {"WWW-Authenticate": "Bearer"},
    errors.Restarting: _RETRY,
    errors.Busy: _RETRY,
}

DESCRIPTIONS = {
    401: "no, unknown or revoked API key",
    403: "a key of a role this route does not admit",
    404: "unknown user (adapt first) or no such route",
    409: "embedding from another model version, or an Idempotency-Key reused with another body",
    413: "body over the size limit",
    415: "the body is not application/json",
    422: "bad input; `field` names it",
    501: "this server cannot forecast: no model it serves says how its state follows the hand (no_forecasts)",
    429: "this key holds as many open streams as it may (FASTADAPT_STREAMS_PER_KEY)",
    503: "the database cannot be reached (store_unavailable: nothing was stored), or the adapt or forecast processes "
    "are restarting (restarting: `stored_unknown` says whether the call may have run) or full (busy), with "
    "Retry-After",
}


def status_of(exc: ServiceError) -> int:
    return next((STATUS[c] for c in type(exc).__mro__ if c in STATUS), 400)


def error_body(exc: ServiceError) -> dict:
    return {"error": exc.code, "message": exc.message, **exc.detail}


def protocol_body(exc: ServiceError) -> dict:
    """The Open Inference Protocol's error: `error` is the message (what its clients show)."""
    return {"error": exc.message, "code": exc.code, **exc.detail}


def error_response(exc: ServiceError, headers: Mapping[str, str] | None = None, path: str = "") -> JSONResponse:
    """The answer to `exc`, in the form of the protocol whose path it is."""
    extra = next((HEADERS[c] for c in type(exc).__mro__ if c in HEADERS), None)
    body = protocol_body(exc) if is_protocol(path) else error_body(exc)
    return JSONResponse(body, status_code=status_of(exc), headers={**(extra or {}), **(headers or {})})


def is_protocol(path: str) -> bool:
    return path == PROTOCOL_PREFIX or path.startswith(PROTOCOL_PREFIX + "/")


async def handle(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError)  # installed for ServiceError (service/http/handlers.py)
    return error_response(exc, path=request.url.path)


def documented(*codes: int, protocol: bool = False) -> dict:
    """`responses` for routes that can answer these error statuses, all in the ErrorOut form (the
    protocol's, ProtocolErrorOut, under /v2)."""
    from service.http.schemas import ErrorOut, ProtocolErrorOut

    model = ProtocolErrorOut if protocol else ErrorOut
    return {c: {"model": model, "description": DESCRIPTIONS[c]} for c in codes}


def invalid_body(errors: list[dict]) -> InvalidBody:
    body = validation_body(errors)
    return InvalidBody(body["message"], field=body["field"], errors=body["errors"])


def validation_body(errors: list[dict]) -> dict:
    """A 422 in the API's form from pydantic's errors: the first one names the field; the input
    itself is never echoed."""
    first = errors[0]
    loc = first["loc"][1:] if first["loc"][:1] in (("body",), ("query",), ("path",), ("header",)) else first["loc"]
    field = ".".join(str(p) for p in loc) or "body"  # a body that is not JSON at all has no location
    clean = [{k: v for k, v in e.items() if k != "input"} for e in errors]
    return {
        "error": "bad_input",
        "field": field,
        "message": f"{field}: {first['msg']}",
        "errors": jsonable_encoder(clean),
    }
