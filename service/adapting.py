"""One /adapt request from its bytes to its answer: strict parsing, the checks, the adaptation, and
the write (with its audit record and change-feed entry), or the refusal (audited too).

It runs in a separate process by default (`adapt_worker`): parsing 1,000 rows and the adaptation
hold the interpreter lock for tens of milliseconds, which would stall every /predict and stream
message of the server meanwhile. With FASTADAPT_ADAPT_PROCESSES=0 it runs in the server's threads.
"""

import hashlib
import json
import re
import time
from dataclasses import dataclass

import numpy as np
from fastapi.exceptions import RequestValidationError
from sqlalchemy.orm import Session, sessionmaker

from models.api import Model
from models.contract import GROUPS
from service import store
from service.access import Caller
from service.errors import BadInput, ServiceError, validation_body
from service.inputs import InputContract, parse_json
from service.routes.convert import embedding_json
from service.runtime import NewVersion
from service.schemas import AdaptRequest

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


def adapt_support(model: Model, support: dict[str, np.ndarray]):
    """φ and its report from a checked support set (episode ids, if any, mark where windows restart)."""
    return model.adapt(*(support[k] for k in GROUPS), episode=support.get("episode"))


def adapt_request(
    raw: bytes,
    content_type: str,
    idem_key: str | None,
    model: Model,
    contract: InputContract,
    sessions: sessionmaker[Session],
    caller: Caller,
    keep_versions: int,
) -> Outcome:
    user_id = ""
    try:
        if idem_key is not None and not IDEMPOTENCY_KEY.match(idem_key):
            raise BadInput("Idempotency-Key", "must be 1 to 128 printable ASCII characters without spaces")
        body = parse_json(content_type, raw, AdaptRequest)
        user_id = body.user_id
        n = len(body.support.state)
        if not contract.min_support <= n <= contract.max_support:
            raise BadInput("support.state", f"needs {contract.min_support} to {contract.max_support} rows, got {n}")
        support = {k: contract.rows(f"support.{k}", getattr(body.support, k), k, n_rows=n) for k in GROUPS}
        if body.support.episode is not None:
            if len(body.support.episode) != n:
                raise BadInput("support.episode", f"needs one id per row ({n}), got {len(body.support.episode)}")
            support["episode"] = np.asarray(body.support.episode, np.int64)
        t0 = time.perf_counter()
        phi, report = adapt_support(model, support)
        seconds = time.perf_counter() - t0
        if not (np.isfinite(phi).all() and np.isfinite([report.support_mse_before, report.support_mse_after]).all()):
            raise BadInput("support", "adaptation gave non-finite numbers for this batch: it is not usable data")
    except ServiceError as e:
        with sessions() as s:
            store.record_refusal(s, caller, "adapt", user_id, e.code)
        return Outcome(e.status, as_json({"error": e.code, "message": e.message, **e.detail}), e.headers, user_id)
    except RequestValidationError as e:
        with sessions() as s:
            store.record_refusal(s, caller, "adapt", user_id, "bad_input")
        return Outcome(422, as_json(validation_body(e.errors())), None, user_id)
    idem = store.Idempotency(idem_key, hashlib.sha256(raw).hexdigest()) if idem_key else None
    new = store.NewEmbedding(phi, model.version, report.support_mse_before, report.support_mse_after, support)
    with sessions() as s:
        row, answer = store.add_embedding(s, user_id, new, caller, keep_versions, embedding_json, idem)
    stored = None
    if row is not None:
        stored = NewVersion(row.user_id, row.version, row.model_version, list(row.vector), row.created_at)
    return Outcome(200, as_json(answer), None, user_id, stored, seconds, n)
