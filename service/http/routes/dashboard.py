"""What dashboards ask: the embedding map, a person's nearest people and adaptation reports, a
summary; and the page itself (plain HTML, CSS and JavaScript in service/http/dashboard/, no build step,
nothing from the internet)."""

import time
from pathlib import Path

import numpy as np
import orjson
from fastapi import APIRouter, Query
from fastapi.responses import FileResponse, Response
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.domain.embedding_space import Snapshot, nearest
from service.errors import StaleEmbedding, UnknownUser
from service.http.access import allowed, open_to_all
from service.http.deps import RuntimeDep, ServicesDep, SessionDep
from service.http.schemas import (
    AdaptationReport,
    DayCount,
    EmbeddingMapOut,
    Neighbour,
    ReportsOut,
    SimilarOut,
    SummaryOut,
    UserIdPath,
)
from service.store import queries

PAGE = Path(__file__).parent.parent / "dashboard"
NEAREST_ON_LOOP = 5_000  # people; above it a search (~10 µs per 1,000 people) leaves the loop
router = APIRouter(tags=["dashboard"])
# The page and its files load nothing from elsewhere, run no inline script and may not be framed
# (no clickjacking of an operator's session), and browsers must not guess their types.
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


class WithPageHeaders:
    """ASGI wrapper that adds PAGE_HEADERS to every answer of the app it wraps (the page's files)."""

    def __init__(self, app: ASGIApp):
        self.app = app
        self.headers = [(k.lower().encode(), v.encode()) for k, v in PAGE_HEADERS.items()]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", ()), *self.headers]
            await send(message)

        await self.app(scope, receive, send_with_headers)


def gain(before: float, after: float) -> float:
    return 1 - after / before if before > 0 else 0.0


@router.get("/dashboard", include_in_schema=True, response_class=FileResponse, **open_to_all())
async def page():
    """The dashboard page (it asks for a dashboard key and keeps it in the browser session)."""
    return FileResponse(PAGE / "index.html", media_type="text/html", headers=PAGE_HEADERS)


_encoded: dict[tuple[int, float], bytes] = {}  # GET /dashboard/map's answer, by the snapshot it encodes


def map_json(snap: Snapshot, model_version: str) -> bytes:
    """The map's answer for a snapshot, kept until the next one (the space cache makes one per change)."""
    m, keep = snap.map, snap.shown.tolist()
    xy = m.xy[snap.shown].tolist()
    points = [{"user_id": m.user_ids[i], "x": x, "y": y} for i, (x, y) in zip(keep, xy, strict=True)]
    body = {"model_version": model_version, "people": len(m.user_ids), "explained_variance": m.explained_variance}
    encoded = orjson.dumps({**body, "points": points})
    _encoded.clear()  # the snapshot before is answered no more
    _encoded[(m.generation, snap.made_at)] = encoded
    return encoded


# The two below answer from the space cache, on the event loop for a small population: in the
# thread pool their Python work would hold the interpreter lock against the loop's thread. For a
# large one the nearest people are found in the thread pool, where numpy's product and partition
# let go of the lock.
@router.get("/dashboard/map", response_model=EmbeddingMapOut, **allowed("dashboard"))
async def embedding_map(svc: ServicesDep):
    """Every served person on the first two principal components of the served embeddings;
    recomputed when they change."""
    snap = svc.embedding_space.get()
    encoded = _encoded.get((snap.map.generation, snap.made_at))
    if encoded is None:  # up to FASTADAPT_MAP_POINTS points: encoded in the thread pool, off the robots' loop
        encoded = await run_in_threadpool(map_json, snap, svc.runtime.model.version)
    return Response(encoded, media_type="application/json")


@router.get("/users/{user_id}/similar", response_model=SimilarOut, **allowed("dashboard", errors=(404,)))
async def similar(svc: ServicesDep, user_id: UserIdPath, k: int = Query(5, ge=1, le=100)):
    """The k people whose embeddings are closest to this person's (this server's model)."""
    try:  # served now, whatever the snapshot says (one registered after it is found by their vector)
        phi = svc.runtime.cached(user_id).phi
    except (UnknownUser, StaleEmbedding):
        raise UnknownUser(user_id) from None
    snap = svc.embedding_space.get()
    if len(snap.user_ids) > NEAREST_ON_LOOP:
        found = await run_in_threadpool(nearest, snap, user_id, k, phi)
    else:
        found = nearest(snap, user_id, k, phi)
    if found is None:
        raise UnknownUser(user_id)
    neighbours = [Neighbour(user_id=u, distance=d) for u, d in found]
    return SimilarOut(user_id=user_id, similar=neighbours, snapshot_age_s=time.monotonic() - snap.made_at)


@router.get("/users/{user_id}/reports", response_model=ReportsOut, **allowed("dashboard", errors=(404,)))
def reports(
    user_id: UserIdPath,
    session: SessionDep,
    offset: int = Query(0, ge=0, le=2**31 - 1),
    limit: int = Query(100, ge=1, le=1000),
):
    """The adaptation report of every version kept, oldest first."""
    if queries.get_user(session, user_id) is None:
        raise UnknownUser(user_id)
    rows, total = queries.versions(session, user_id, offset, limit)
    stored = AdaptationReport.model_fields.keys() - {"gain"}  # the version's own columns
    gains = [gain(r.support_mse_before, r.support_mse_after) for r in rows]
    out = [AdaptationReport(**{k: getattr(r, k) for k in stored}, gain=g) for r, g in zip(rows, gains, strict=True)]
    return ReportsOut(user_id=user_id, reports=out, total=total, offset=offset, limit=limit)


@router.get("/dashboard/summary", response_model=SummaryOut, **allowed("dashboard"))
def summary(session: SessionDep, runtime: RuntimeDep):
    """People, versions, adaptations per day, and the median gain of adaptation over φ = 0."""
    s = queries.summary(session)
    gains = [gain(b, a) for b, a in s["current"]]
    return SummaryOut(
        model_version=runtime.model.version,
        people=s["people"],
        versions=s["versions"],
        adaptations_per_day=[DayCount(day=d, adaptations=n) for d, n in s["per_day"]],
        median_gain=float(np.median(gains)) if gains else None,
    )
