"""The service's typed errors: a stable `code` for machines, a message that tells the caller what
to do, and details. They know nothing of HTTP: service/http/errors.py maps each to its status."""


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
