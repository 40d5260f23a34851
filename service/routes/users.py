from fastapi import APIRouter, Query, Response

from service import store
from service.access import allowed
from service.deps import CallerDep, RuntimeDep, SessionDep, WriteSessionDep
from service.errors import UnknownUser
from service.routes.convert import embedding_out, user_summary
from service.schemas import History, UserDetail, UserPage

router = APIRouter(prefix="/users", tags=["users"])
Offset = Query(0, ge=0, le=2**31 - 1)


@router.get("", response_model=UserPage, **allowed("dashboard"))
def list_users(session: SessionDep, offset: int = Offset, limit: int = Query(50, ge=1, le=500)):
    users, total = store.list_users(session, offset, limit)
    return UserPage(users=[user_summary(u) for u in users], total=total, offset=offset, limit=limit)


@router.get("/{user_id}", response_model=UserDetail, **allowed("dashboard", errors=(404,)))
def get_user(user_id: str, session: SessionDep):
    """The user's current embedding and its adaptation report (with the key that made it)."""
    user, row = store.get_user(session, user_id), store.current_embedding(session, user_id)
    if user is None or row is None:
        raise UnknownUser(user_id)
    return UserDetail(**user_summary(user).model_dump(), current=embedding_out(row))


@router.get("/{user_id}/embeddings", response_model=History, **allowed("dashboard", errors=(404,)))
def get_history(user_id: str, session: SessionDep, offset: int = Offset, limit: int = Query(100, ge=1, le=1000)):
    """The versions kept (FASTADAPT_KEEP_VERSIONS), oldest first, a page at a time."""
    if store.get_user(session, user_id) is None:
        raise UnknownUser(user_id)
    rows, total = store.history(session, user_id, offset, limit)
    return History(
        user_id=user_id, embeddings=[embedding_out(r) for r in rows], total=total, offset=offset, limit=limit
    )


@router.delete("/{user_id}", status_code=204, **allowed("operator", errors=(404,)))
def delete_user(user_id: str, session: WriteSessionDep, runtime: RuntimeDep, caller: CallerDep):
    """Remove the user, every embedding version and support set."""
    version = store.delete_user(session, user_id, caller)
    if version is None:
        raise UnknownUser(user_id)
    runtime.forget(user_id, version)
    return Response(status_code=204)
