import hashlib
import re
import time

import numpy as np
from fastapi import APIRouter, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from models.contract import GROUPS
from service import observe, store
from service.access import Caller, allowed
from service.deps import CallerDep, RuntimeDep, SettingsDep, WriteSessionDep
from service.errors import BadInput, ServiceError
from service.inputs import InputContract, documented_body, parse_json
from service.observe import note_user
from service.routes.convert import embedding_json
from service.runtime import Runtime
from service.schemas import AdaptRequest, EmbeddingOut
from service.settings import Settings

router = APIRouter(tags=["adapt"])
_IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,128}$")  # printable ASCII, no spaces


IDEMPOTENCY_HEADER = {
    "name": "Idempotency-Key",
    "in": "header",
    "required": False,
    "schema": {"type": "string", "minLength": 1, "maxLength": 128, "pattern": _IDEMPOTENCY_KEY.pattern},
    "description": "a retry with the same key and body gets the first answer and makes no new version",
}


@router.post(
    "/adapt",
    response_model=EmbeddingOut,
    **allowed(
        "operator",
        {**documented_body(AdaptRequest), "parameters": [IDEMPOTENCY_HEADER]},
        (409, 413, 415),
    ),
)
async def adapt(
    request: Request, runtime: RuntimeDep, settings: SettingsDep, session: WriteSessionDep, caller: CallerDep
):
    """Adapt the model to a user from a support batch and store the embedding as a new version."""
    # A body parameter would decode the JSON (10 ms for 1,000 samples) on the event loop, stalling
    # every /predict meanwhile; here decoding, checks, adaptation and the write all run in the
    # thread pool (docs/BENCHMARKS.md).
    raw, headers = await request.body(), request.headers
    contract = request.app.state.contract
    body = await run_in_threadpool(
        _adapt,
        request,
        raw,
        headers.get("content-type", ""),
        headers.get("idempotency-key"),
        runtime,
        contract,
        settings,
        session,
        caller,
    )
    return JSONResponse(body)


def _adapt(
    request: Request,
    raw,
    content_type,
    idem_key,
    runtime: Runtime,
    contract: InputContract,
    settings: Settings,
    session: Session,
    caller: Caller,
) -> dict:
    user_id = ""
    try:
        if idem_key is not None and not _IDEMPOTENCY_KEY.match(idem_key):
            raise BadInput("Idempotency-Key", "must be 1 to 128 printable ASCII characters without spaces")
        body = parse_json(content_type, raw, AdaptRequest)
        user_id = body.user_id
        note_user(request, user_id)
        n = len(body.support.state)
        if not contract.min_support <= n <= contract.max_support:
            raise BadInput("support.state", f"needs {contract.min_support} to {contract.max_support} rows, got {n}")
        support = {k: contract.rows(f"support.{k}", getattr(body.support, k), k, n_rows=n) for k in GROUPS}
        t0 = time.perf_counter()
        phi, report = runtime.adapt(support)
        observe.ADAPT.observe(time.perf_counter() - t0)
        observe.SUPPORT_ROWS.observe(n)
        if not (np.isfinite(phi).all() and np.isfinite([report.support_mse_before, report.support_mse_after]).all()):
            raise BadInput("support", "adaptation gave non-finite numbers for this batch: it is not usable data")
    except (ServiceError, RequestValidationError) as e:
        store.record_refusal(session, caller, "adapt", user_id, getattr(e, "code", "bad_input"))
        raise
    idem = store.Idempotency(idem_key, hashlib.sha256(raw).hexdigest()) if idem_key else None
    new = store.NewEmbedding(phi, runtime.model.version, report.support_mse_before, report.support_mse_after, support)
    row, answer = store.add_embedding(session, user_id, new, caller, settings.keep_versions, embedding_json, idem)
    if row is not None:
        runtime.remember(row)
    return answer
