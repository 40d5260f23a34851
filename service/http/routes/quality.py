"""Live prediction quality (service/domain/quality.py): what the streams show of each person, from
this process's book and the summaries other processes publish (service/domain/live_books.py), so
both planes show the same people. Both routes run in the thread pool, their answers encoded there:
they may read the store, and a page holds up to 500 reports."""

import os

import orjson
from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from service.http.access import allowed
from service.http.deps import RuntimeDep, ServicesDep
from service.http.schemas import QualityOut, QualityPage, UserIdPath

router = APIRouter(tags=["quality"])


def _process(svc) -> dict:
    return {"pid": os.getpid(), "plane": svc.settings.plane}


@router.get("/users/{user_id}/quality", response_model=QualityOut, **allowed("dashboard", errors=(404, 409)))
async def get_quality(user_id: UserIdPath, svc: ServicesDep, runtime: RuntimeDep):
    """The person's live MSE beside their stored support MSE, and their drift state, from the
    process that scored them most recently (`process` names it; `books` counts the processes
    holding a book of them)."""
    runtime.cached(user_id)  # 404 for nobody, 409 for an embedding of another model

    def answer() -> Response:
        own = {**svc.quality.report(user_id), "process": _process(svc)}
        return _json(svc.books.report(user_id, own))

    return await run_in_threadpool(answer)


@router.get("/dashboard/quality", response_model=QualityPage, **allowed("dashboard"))
async def dashboard_quality(
    svc: ServicesDep, offset: int = Query(0, ge=0, le=2**31 - 1), limit: int = Query(50, ge=1, le=500)
):
    """A page of the people any process has scored (this one, and those whose summaries are fresh):
    those in drift first, then the most recently scored. Its cost is the page's and the summaries',
    never the population's."""
    process = _process(svc)

    def answer() -> Response:
        people, total = svc.books.page(offset, limit, process)
        return _json({"people": people, "total": total, "offset": offset, "limit": limit, "process": process})

    return await run_in_threadpool(answer)


def _json(body: dict) -> Response:
    """Encoded in the thread pool, as plain JSON: a page of 500 reports through the response
    model's validation on the event loop held it for tens of milliseconds (docs/BENCHMARKS.md)."""
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")
