"""Every route declares who may call it with `allowed(role)` (enforced, and written into the
OpenAPI document); /healthz and /readyz are `open_to_all()`. The key ring itself is the domain's
(service/domain/access.py)."""

from fastapi import Depends, Request

from service.domain.access import roles_for
from service.http.errors import documented
from service.http.services import services
from service.values import Caller

SCHEME = "ApiKey"  # the name of the security scheme in the OpenAPI document


class _Require:
    def __init__(self, roles: list[str]):
        self.roles = roles

    async def __call__(self, request: Request) -> None:
        request.state.caller = services(request).keys.check(request.scope["headers"], self.roles)


def allowed(
    role: str | tuple[str, ...], openapi_extra: dict | None = None, errors: tuple[int, ...] = (), protocol: bool = False
) -> dict:
    """Route keyword arguments for a route of `role` (or of each of several): the check, and its
    documentation (with more `openapi_extra` and error `responses` of the route's own)."""
    roles = list(dict.fromkeys(r for one in ((role,) if isinstance(role, str) else role) for r in roles_for(one)))
    return {
        "dependencies": [Depends(_Require(roles))],
        "openapi_extra": {"x-roles": roles, "security": [{SCHEME: []}], **(openapi_extra or {})},
        "responses": documented(401, 403, 422, 503, *(errors or ()), protocol=protocol),
    }


def open_to_all() -> dict:
    return {"openapi_extra": {"x-roles": [], "security": []}}


async def get_caller(request: Request) -> Caller:
    return request.state.caller
