from fastapi import APIRouter, Query, Response

from service import store
from service.deps import RuntimeDep, SessionDep, WriteSessionDep
from service.errors import UnknownUser
from service.routes.convert import embedding_out, user_summary
from service.schemas import History, UserDetail, UserPage

router = APIRouter(prefix="/users", tags=["users"])


@router.get("", response_model=UserPage)
def list_users(session: SessionDep, offset: int = Query(0, ge=0), limit: int = Query(50, ge=1, le=500)):
    users, total = store.list_users(session, offset, limit)
    return UserPage(users=[user_summary(u) for u in users], total=total, offset=offset, limit=limit)


@router.get("/{user_id}", response_model=UserDetail, responses={404: {}})
def get_user(user_id: str, session: SessionDep):
    """The user's current embedding and its adaptation report."""
    user, row = store.get_user(session, user_id), store.current_embedding(session, user_id)
    if user is None or row is None:
        raise UnknownUser(user_id)
    return UserDetail(**user_summary(user).model_dump(), current=embedding_out(row))


@router.get("/{user_id}/embeddings", response_model=History, responses={404: {}})
def get_history(user_id: str, session: SessionDep):
    rows = store.history(session, user_id)
    if not rows:
        raise UnknownUser(user_id)
    return History(user_id=user_id, embeddings=[embedding_out(r) for r in rows])


@router.delete("/{user_id}", status_code=204, responses={404: {}})
def delete_user(user_id: str, session: WriteSessionDep, runtime: RuntimeDep):
    """Remove the user, every embedding version and support set."""
    if not store.delete_user(session, user_id):
        raise UnknownUser(user_id)
    runtime.forget(user_id)
    return Response(status_code=204)
