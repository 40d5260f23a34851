"""The tasks of the adapt processes (FASTADAPT_ADAPT_PROCESSES; behind the seam of
service/domain/offload.py): /adapt (its body parsed and checked here) and the parsing of large bodies
(/predict/batch, /predict/horizon, a stream's forecast messages, the Open Inference Protocol's).
Re-adaptation's task is the domain's own (service/domain/users.py `new_version`). Each process has
its own interpreter lock (and, where it adapts, its own model and store connection): on the event
loop, or even in a thread of the server, that work would stall every /predict and stream message
meanwhile.

Each task takes the process's `Context` (service/start/worker.py makes it as the process starts;
with no processes, the server's own objects, and the tasks run in its threads). None of them
encodes an answer: the route does."""

import hashlib
import re
from dataclasses import dataclass

import numpy as np

from models.contract import GROUPS
from service.domain.runtime import NewVersion
from service.domain.users import Worker, refuse_registration, register
from service.errors import BadInput, IdempotencyConflict, ServiceError
from service.http import binary
from service.http.inputs import InputContract, batch_body, horizon_body, parse_json
from service.http.inputs import stream_text as parse_stream_text
from service.http.oip import Inference, parse
from service.http.schemas import AdaptRequest
from service.values import Caller, Idempotency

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


@dataclass(frozen=True)
class Context(Worker):
    """A Worker, and the input contract the parsers check bodies against."""

    contract: InputContract


def adapt(c: Context, raw: bytes, content_type: str, idem_key: str | None, caller: Caller) -> Outcome:
    """An /adapt body → the domain's registration; a refusal is audited (a reused key's conflict
    excepted: nothing was tried)."""
    user_id = binary.user_id_of(raw) if is_binary(content_type) else ""  # audited even if the rest is refused
    try:
        if idem_key is not None and not IDEMPOTENCY_KEY.match(idem_key):
            raise BadInput("Idempotency-Key", "must be 1 to 128 printable ASCII characters without spaces")
        user_id, support = read_support(c.contract, content_type, raw)
        support = checked_support(c.contract, support)
        idem = None
        if idem_key:
            idem = Idempotency(idem_key, hashlib.sha256(raw).hexdigest(), c.settings.idempotency_ttl_s)
        version, new, seconds = register(c, user_id, support, caller, idem)
    except ServiceError as e:
        if not isinstance(e, IdempotencyConflict):
            refuse_registration(c, caller, user_id, e.code)
        return Outcome(user_id, error=e)
    return Outcome(user_id, version, new, seconds, len(support["state"]))


def batch(c: Context, raw: bytes, content_type: str):
    """A /predict/batch body → (user id, rows, recent rows); its errors are raised as they are."""
    return batch_body(c.contract, content_type, raw)


def horizon(c: Context, raw: bytes, content_type: str):
    """A /predict/horizon body → inputs.horizon_body's tuple; its errors are raised as they are."""
    return horizon_body(c.contract, content_type, raw)


def stream_text(c: Context, raw: bytes):
    """A large text message of the stream (a forecast's) → its row and plans (inputs.stream_text)."""
    return parse_stream_text(c.contract, raw)


def infer_body(c: Context, raw: bytes, content_type: str, header_length: str | None) -> Inference:
    """An Open Inference Protocol body (service/http/oip.py) → its Inference; errors raised as they are."""
    return parse(raw, content_type, header_length)
