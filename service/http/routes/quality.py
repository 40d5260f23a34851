"""Live prediction quality (service/domain/quality.py): what the streams show of each person, from
this process's book and the summaries other processes publish (service/domain/live_books.py), so
both planes show the same people. Both routes run in the thread pool: they may read the store."""

import os

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool

from service.http.access import allowed
from service.http.deps import RuntimeDep
from service.http.schemas import QualityOut, QualityPage, UserIdPath

router = APIRouter(tags=["quality"])


def _process(request: Request) -> dict:
    return {"pid": os.getpid(), "plane": request.app.state.settings.plane}


@router.get("/users/{user_id}/quality", response_model=QualityOut, **allowed("dashboard", errors=(404, 409)))
async def get_quality(user_id: UserIdPath, request: Request, runtime: RuntimeDep):
    """The person's live MSE beside their stored support MSE, and their drift state, from the
    process that scored them most recently (`process` names it; `books` counts the processes
    holding a book of them)."""
    runtime.cached(user_id)  # 404 for nobody, 409 for an embedding of another model
    own = {**request.app.state.quality.report(user_id), "process": _process(request)}
    return await run_in_threadpool(request.app.state.books.report, user_id, own)


@router.get("/dashboard/quality", response_model=QualityPage, **allowed("dashboard"))
async def dashboard_quality(
    request: Request, offset: int = Query(0, ge=0, le=2**31 - 1), limit: int = Query(50, ge=1, le=500)
):
    """A page of the people any process has scored (this one, and those whose summaries are fresh):
    those in drift first, then the most recently scored. Its cost is the page's and the summaries',
    never the population's."""
    process = _process(request)
    people, total = await run_in_threadpool(request.app.state.books.page, offset, limit, process)
    return {
        "people": people,
        "total": total,
        "offset": offset,
        "limit": limit,
        "process": process,
    }
