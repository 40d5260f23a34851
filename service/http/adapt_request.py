"""An /adapt body's parsing and checks (strict JSON or the binary form), and what its task
(service/http/tasks.py `adapt`) tells the route.

Parsing runs in an adapt process by default: 1,000 rows and the adaptation after them hold the
interpreter lock for tens of milliseconds, which would stall every /predict and stream message of
the server meanwhile. With FASTADAPT_ADAPT_PROCESSES=0 it runs in the server's threads."""

import re
from dataclasses import dataclass

import numpy as np

from models.contract import GROUPS
from service.domain.runtime import NewVersion
from service.errors import BadInput, ServiceError
from service.http import binary
from service.http.inputs import InputContract, parse_json
from service.http.schemas import AdaptRequest

IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,128}$")  # printable ASCII, no spaces


@dataclass
class Outcome:
    """What the route answers and the serving process must learn (all picklable): the version
    answered, or the error (audited already); the person's id, for the access log, either way."""

    user_id: str
    version: NewVersion | None = None
    new: bool = False  # a new version, not the one an earlier request with the same key made
    adapt_seconds: float | None = None
    rows: int | None = None
    error: ServiceError | None = None


def is_binary(content_type: str) -> bool:
    return content_type.split(";", 1)[0].strip().lower() == binary.MEDIA_TYPE


def read_support(contract: InputContract, content_type: str, raw: bytes):
    """An /adapt body, JSON or binary (service/http/binary.py) → (user id, its support, unchecked)."""
    if is_binary(content_type):
        return binary.decode_support(raw, contract.dims, contract.max_support)
    body = parse_json(content_type, raw, AdaptRequest)
    return body.user_id, body.support


def checked_support(contract: InputContract, support) -> dict[str, np.ndarray]:
    """The support's arrays (float32, episode ids int64) once its row counts and ranges hold."""
    n = len(support["state"] if isinstance(support, dict) else support.state)
    contract.check_support_rows(n)
    if isinstance(support, dict):  # binary: arrays already
        for g in GROUPS:
            contract.check_range(f"support.{g}", g, support[g])
        return support
    arrays = {k: contract.rows(f"support.{k}", getattr(support, k), k, n_rows=n) for k in GROUPS}
    if support.episode is not None:
        if len(support.episode) != n:
            raise BadInput("support.episode", f"needs one id per row ({n}), got {len(support.episode)}")
        arrays["episode"] = np.asarray(support.episode, np.int64)
    return arrays
