"""One /adapt request from its bytes to its answer: strict parsing and the checks here, then the
domain's one use case (service/domain/people.py `register`), then the answer encoded; or the
refusal, audited too.

It runs in an adapt process by default (service/http/adapt_processes.py): parsing 1,000 rows and the
adaptation hold the interpreter lock for tens of milliseconds, which would stall every /predict and
stream message of the server meanwhile. With FASTADAPT_ADAPT_PROCESSES=0 it runs in the server's threads.
"""

import hashlib
import json
import re
from dataclasses import dataclass

import numpy as np

from models.contract import GROUPS
from service.domain.people import refuse_registration, register
from service.domain.runtime import NewVersion
from service.errors import BadInput, IdempotencyConflict, ServiceError
from service.http import binary
from service.http.convert import embedding_json
from service.http.errors import HEADERS, error_body, status_of
from service.http.inputs import InputContract, parse_json
from service.http.schemas import AdaptRequest
from service.store import queries
from service.store.keys import Caller

IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,128}$")  # printable ASCII, no spaces


@dataclass
class Outcome:
    """What the route answers, and what the serving process must learn (all picklable). The answer
    is encoded here, in the adapt process, to leave the serving thread less to do."""

    status: int
    content: bytes  # the JSON answer
    headers: dict | None = None
    user_id: str = ""
    stored: NewVersion | None = None
    adapt_seconds: float | None = None
    rows: int | None = None


def as_json(body: dict) -> bytes:
    """JSON as the service's JSONResponse writes it."""
    return json.dumps(body, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()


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


def adapt_request(raw: bytes, content_type: str, idem_key: str | None, caller: Caller, c) -> Outcome:
    """`c`: the adapt processes' Context (settings, models, contract, sessions)."""
    user_id = binary.user_id_of(raw) if is_binary(content_type) else ""  # audited even if the rest is refused
    idem = None
    try:
        if idem_key is not None and not IDEMPOTENCY_KEY.match(idem_key):
            raise BadInput("Idempotency-Key", "must be 1 to 128 printable ASCII characters without spaces")
        user_id, support = read_support(c.contract, content_type, raw)
        support = checked_support(c.contract, support)
        if idem_key:
            idem = queries.Idempotency(idem_key, hashlib.sha256(raw).hexdigest(), c.settings.idempotency_ttl_s)
        row, new, seconds = register(c.sessions, c.models, user_id, support, caller, c.settings.keep_versions, idem)
    except ServiceError as e:
        if not isinstance(e, IdempotencyConflict):  # a conflict is no refused write: nothing was tried
            refuse_registration(c.sessions, caller, user_id, e.code)
        return Outcome(status_of(e), as_json(error_body(e)), HEADERS.get(type(e)), user_id)
    stored = NewVersion.of(row) if new else None
    return Outcome(200, as_json(embedding_json(row)), None, user_id, stored, seconds, len(support["state"]))
