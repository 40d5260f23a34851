from fastapi import APIRouter, Query

from service.http.access import allowed
from service.http.convert import audit_out
from service.http.deps import SessionDep
from service.http.schemas import AuditPage
from service.store import queries

router = APIRouter(tags=["audit"])


@router.get("/audit", response_model=AuditPage, **allowed("operator"))
def audit_trail(session: SessionDep, offset: int = Query(0, ge=0, le=2**31 - 1), limit: int = Query(50, ge=1, le=500)):
    """Every write (adapt, delete, key made or revoked): who, to whom, when, and the outcome."""
    events, total = queries.audit_page(session, offset, limit)
    return AuditPage(events=[audit_out(e) for e in events], total=total, offset=offset, limit=limit)
