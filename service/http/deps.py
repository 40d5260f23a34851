"""One typed dependency per cross-cutting concern."""

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from service.domain.runtime import Runtime
from service.http.access import get_caller
from service.http.services import Services, services
from service.values import Caller


# async although they do no I/O: FastAPI runs a sync dependency in the thread pool, and that hop
# would cost /predict more than its model arithmetic.
async def get_services(request: Request) -> Services:
    return services(request)


async def get_runtime(request: Request) -> Runtime:
    return services(request).runtime


def get_session(request: Request) -> Iterator[Session]:
    with services(request).read_sessions() as session:
        yield session


ServicesDep = Annotated[Services, Depends(get_services)]  # everything start-up made (service/http/services.py)
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
SessionDep = Annotated[Session, Depends(get_session)]
CallerDep = Annotated[Caller, Depends(get_caller)]  # set by the route's access.allowed(...) check
