"""One exception per documented error of the API (docs/OPERATIONS.md, "API"), all FastadaptError."""


class FastadaptError(Exception):
    """An error answer: `status`, the API's `code` and `message`, and the whole JSON `body`."""

    def __init__(self, status: int, body: dict):
        self.status, self.body = status, body
        self.code, self.message = body.get("error", "error"), body.get("message", "")
        super().__init__(f"{status} {self.code}: {self.message}")


class NotAuthorized(FastadaptError):
    """401: no, unknown or revoked key."""


class Forbidden(FastadaptError):
    """403: the key's role may not call this; `required_roles` says who may."""

    @property
    def required_roles(self) -> list[str]:
        return self.body.get("required_roles", [])


class UnknownUser(FastadaptError):
    """404: nobody by that id (adapt them first)."""

    @property
    def user_id(self) -> str:
        return self.body.get("user_id", "")


class NotFound(FastadaptError):
    """404: no such route."""


class StaleEmbedding(FastadaptError):
    """409: the person's embedding is of another model; both versions are given."""

    @property
    def embedding_model_version(self) -> str:
        return self.body.get("embedding_model_version", "")

    @property
    def model_version(self) -> str:
        return self.body.get("model_version", "")


class Conflict(FastadaptError):
    """409: an Idempotency-Key reused with another body, or a person changed meanwhile."""


class BodyTooLarge(FastadaptError):
    """413: send fewer rows."""


class UnsupportedMediaType(FastadaptError):
    """415."""


class BadInput(FastadaptError):
    """422: `field` names what is wrong."""

    @property
    def field(self) -> str:
        return self.body.get("field", "")


class WrongPlane(FastadaptError):
    """421: this server serves the other plane; `served_at` is where, if the server was told."""

    @property
    def served_at(self) -> str | None:
        return self.body.get("served_at")


class MethodNotAllowed(FastadaptError):
    """405: the route takes other methods (the Allow header lists them)."""


class StoreUnavailable(FastadaptError):
    """503: the database cannot be reached; nothing was stored. Safe to retry."""


class Unavailable(FastadaptError):
    """503 `restarting` or `busy`: the adapt processes are restarting or full; nothing was stored.
    Retry after `retry_after` seconds (the Retry-After header)."""

    retry_after: float | None = None


class TooManyStreams(FastadaptError):
    """429: this key holds as many open streams as the server allows; close one first."""


class ServerError(FastadaptError):
    """Any other 5xx."""


class NoForecasts(FastadaptError):
    """501: this server cannot forecast over a horizon (no model it serves has kinematics)."""


class StreamClosed(Exception):
    """The server closed a stream: `code` and `reason` (4404 deleted, 4409 other model, 4408 not
    reading, 4401 key revoked)."""

    def __init__(self, code: int, reason: str):
        self.code, self.reason = code, reason
        super().__init__(f"stream closed {code}: {reason}")


_BY_CODE = {
    "unauthorized": NotAuthorized,
    "forbidden": Forbidden,
    "forbidden_origin": Forbidden,
    "unknown_user": UnknownUser,
    "not_found": NotFound,
    "method_not_allowed": MethodNotAllowed,
    "wrong_plane": WrongPlane,
    "stale_embedding": StaleEmbedding,
    "idempotency_conflict": Conflict,
    "conflict": Conflict,
    "body_too_large": BodyTooLarge,
    "unsupported_media_type": UnsupportedMediaType,
    "bad_input": BadInput,
    "store_unavailable": StoreUnavailable,
    "restarting": Unavailable,
    "busy": Unavailable,
    "too_many_streams": TooManyStreams,
    "internal": ServerError,
    "no_forecasts": NoForecasts,
}


def error_for(status: int, body, retry_after: str | None = None) -> FastadaptError:
    body = body if isinstance(body, dict) else {"message": str(body)}
    cls = _BY_CODE.get(body.get("error")) or (ServerError if status >= 500 else FastadaptError)
    error = cls(status, body)
    if isinstance(error, Unavailable) and retry_after is not None:
        try:
            error.retry_after = float(retry_after)
        except ValueError:
            pass
    return error
