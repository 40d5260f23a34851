from fastapi import APIRouter, Query, Request, Response

from service.domain.users import delete
from service.errors import UnknownUser
from service.http.access import allowed
from service.http.convert import embedding_answer, embedding_out, user_summary
from service.http.deps import CallerDep, RuntimeDep, ServicesDep, SessionDep
from service.http.inputs import documented_body, parse_json
from service.http.schemas import EmbeddingOut, ReadaptRequest, UserDetail, UserIdPath, UserPage, Versions
from service.store import queries

router = APIRouter(prefix="/users", tags=["users"])
Offset = Query(0, ge=0, le=2**31 - 1)


@router.get("", response_model=UserPage, **allowed("dashboard"))
def list_users(
    session: SessionDep,
    offset: int = Offset,
    limit: int = Query(50, ge=1, le=500),
    q: str = Query("", max_length=128, description="only ids that contain this text"),
):
    users, total = queries.list_users(session, offset, limit, q)
    return UserPage(users=[user_summary(u) for u in users], total=total, offset=offset, limit=limit)


@router.get("/{user_id}", response_model=UserDetail, **allowed("dashboard", errors=(404,)))
def get_user(user_id: UserIdPath, session: SessionDep):
    """The user's current embedding and its adaptation report (with the key that made it)."""
    user, row = queries.get_user(session, user_id), queries.current_embedding(session, user_id)
    if user is None or row is None:
        raise UnknownUser(user_id)
    return UserDetail(**user_summary(user).model_dump(), current=embedding_out(row))


@router.get("/{user_id}/embeddings", response_model=Versions, **allowed("dashboard", errors=(404,)))
def get_versions(
    user_id: UserIdPath, session: SessionDep, offset: int = Offset, limit: int = Query(100, ge=1, le=1000)
):
    """The versions kept (FASTADAPT_KEEP_VERSIONS), oldest first, a page at a time."""
    if queries.get_user(session, user_id) is None:
        raise UnknownUser(user_id)
    rows, total = queries.versions(session, user_id, offset, limit)
    return Versions(
        user_id=user_id, embeddings=[embedding_out(r) for r in rows], total=total, offset=offset, limit=limit
    )


def _optional_body() -> dict:
    extra = documented_body(ReadaptRequest)
    extra["requestBody"]["required"] = False  # no body: source stored
    return extra


@router.post(
    "/{user_id}/readapt", response_model=EmbeddingOut, **allowed("operator", _optional_body(), (404, 409, 415))
)
async def readapt_user(user_id: UserIdPath, request: Request, svc: ServicesDep, caller: CallerDep):
    """Re-adapt the person to this server's model, stored as a new version: from the support set of
    their newest version (`source` stored, the default), or from the rows this process's streams
    buffered for them (`live`; they become the new version's support set). 422 names why it
    cannot be done (other widths, too few live rows, rows only of keys not allowed to supply the
    person: an operator allows a key with `fastadapt keys supplies`)."""
    raw = await request.body()
    # The strict parser of every body (one key once, no unknown keys), not the framework's.
    body = parse_json(request.headers.get("content-type", ""), raw, ReadaptRequest) if raw.strip() else None
    live = svc.quality if body is not None and body.source == "live" else None
    return embedding_answer(await svc.readapting(user_id, caller, live_from=live))


@router.delete("/{user_id}", status_code=204, **allowed("operator", errors=(404,)))
def delete_user(user_id: UserIdPath, svc: ServicesDep, runtime: RuntimeDep, caller: CallerDep):
    """Remove the user, every embedding version and support set."""
    if not delete(svc.write_sessions, runtime, svc.quality, user_id, caller):
        raise UnknownUser(user_id)
    return Response(status_code=204)
