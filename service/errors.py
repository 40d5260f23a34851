"""Every typed error of the service, domain and HTTP alike: a stable `code` for machines, a message
that tells the caller what to do, and details. They know nothing of HTTP: service/http/errors.py
maps each to its status and body."""

RETRY_AFTER_S = 2  # what a 503 of the adapt or forecast processes tells the client to wait


class ServiceError(Exception):
    code = "error"

    def __init__(self, message: str, **detail):
        super().__init__(message)
        self.message, self.detail = message, detail

    def __reduce__(self):  # raised in an adapt process, raised again in the server as it was
        return _rebuilt, (type(self), self.message, self.detail)


def _rebuilt(cls: type[ServiceError], message: str, detail: dict) -> ServiceError:
    error = Exception.__new__(cls)
    ServiceError.__init__(error, message, **detail)
    return error


class UnknownUser(ServiceError):
    code = "unknown_user"

    def __init__(self, user_id: str):
        super().__init__(f"no embedding for user {user_id!r}: POST /adapt with a support batch first", user_id=user_id)


class BadInput(ServiceError):
    code = "bad_input"

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}", field=field)


class CannotReadapt(BadInput):
    """A re-adaptation this model cannot make from the source asked for; `reason` says why."""

    def __init__(self, user_id: str, reason: str):
        super().__init__("support", f"cannot re-adapt {user_id!r}: {reason}")
        self.reason = reason


class InvalidBody(ServiceError):
    """A body that fails its schema, in the form of FastAPI's 422 (service/http/errors.py
    `invalid_body`), and one that can travel out of an adapt process."""

    code = "bad_input"


class StaleEmbedding(ServiceError):
    code = "stale_embedding"

    def __init__(self, user_id: str, embedding_model: str, serving_model: str):
        super().__init__(
            f"user {user_id!r} was adapted under model {embedding_model}, but this server runs model "
            f"{serving_model}: POST /adapt again to re-adapt the user",
            user_id=user_id,
            embedding_model_version=embedding_model,
            model_version=serving_model,
        )


class NoForecasts(ServiceError):
    code = "no_forecasts"

    def __init__(self):
        super().__init__(
            "this server's models do not say how their state follows the hand (a checkpoint's `kinematics`): "
            "it cannot forecast over a horizon"
        )


class Conflict(ServiceError):
    code = "conflict"


class IdempotencyConflict(ServiceError):
    code = "idempotency_conflict"

    def __init__(self, key: str):
        super().__init__(f"Idempotency-Key {key!r} was used before with another body: use a new key for a new request")


class Unauthorized(ServiceError):
    code = "unauthorized"


class Forbidden(ServiceError):
    code = "forbidden"

    def __init__(self, roles: list[str], key_name: str, key_role: str):
        super().__init__(
            f"this route needs a key of role {' or '.join(roles)}; key {key_name!r} has role {key_role}",
            required_roles=roles,
        )


class StoreUnavailable(ServiceError):
    code = "store_unavailable"

    def __init__(self):
        super().__init__("the database cannot be reached; nothing was stored: retry later")


class Restarting(ServiceError):
    code = "restarting"

    def __init__(self, why: str, started: bool = False, name: str = "adapt processes"):
        # A call that never reached a process stored nothing; one whose process died or hung under
        # it may have stored its version first (an /adapt retried with its Idempotency-Key makes
        # no second one).
        what = "it may have been stored before" if started else "nothing was stored"
        super().__init__(f"the {name} are restarting ({why}); {what}: retry shortly", stored_unknown=started)


class Busy(ServiceError):
    code = "busy"

    def __init__(self, limit: int, name: str = "adapt processes"):
        super().__init__(f"{limit} requests already wait for the {name}; nothing was stored: retry shortly")


class ForeignOrigin(ServiceError):
    code = "forbidden_origin"

    def __init__(self, origin: str):
        super().__init__(
            f"a page of {origin[:100]!r} may not open this stream: add the origin to FASTADAPT_STREAM_ORIGINS"
        )


class UnsupportedMediaType(ServiceError):
    code = "unsupported_media_type"

    def __init__(self, got: str):
        super().__init__(f"the body must be JSON: send content-type application/json (got {got or 'none'!r})")


class BodyTooLarge(ServiceError):
    code = "body_too_large"

    def __init__(self, max_bytes: int, fewer: str = "rows"):
        super().__init__(f"request body over {max_bytes} bytes: send fewer {fewer}")


class WrongPlane(ServiceError):
    code = "wrong_plane"


class NotFound(ServiceError):
    code = "not_found"


class MethodNotAllowed(ServiceError):
    code = "method_not_allowed"


class TooManyStreams(ServiceError):
    code = "too_many_streams"

    def __init__(self, key_name: str, limit: int):
        super().__init__(f"key {key_name!r} already holds {limit} open streams: close one first", limit=limit)


class Internal(ServiceError):
    code = "internal"
