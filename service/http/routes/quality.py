"""Live prediction quality (service/domain/quality.py): what this process's streams show of each
person. Served on both planes: the predict plane answers the streams, so it holds their scores."""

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
    """The person's live MSE beside their stored support MSE, and their drift state, as scored by
    this process (each process scores the streams it answers)."""
    runtime.cached(user_id)  # 404 for nobody, 409 for an embedding of another model
    return {**request.app.state.quality.report(user_id), "process": _process(request)}


@router.get("/dashboard/quality", response_model=QualityPage, **allowed("dashboard"))
async def dashboard_quality(
    request: Request, offset: int = Query(0, ge=0, le=2**31 - 1), limit: int = Query(50, ge=1, le=500)
):
    """A page of the people this process has scored and still serves: those in drift first, then
    the most recently scored. Built in the thread pool: its cost is the page's, not the population's."""
    process = _process(request)
    people, total = await run_in_threadpool(request.app.state.quality.page, offset, limit)
    return {
        "people": [{**r, "process": process} for r in people],
        "total": total,
        "offset": offset,
        "limit": limit,
        "process": process,
    }
