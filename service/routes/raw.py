"""Routes that skip FastAPI's per-request parameter solving, for the hot path.

A RawRoute endpoint takes the Request and returns a Response itself. On this machine that saves
about 80 µs a request, several times the model's arithmetic (docs/BENCHMARKS.md). Since it skips
dependencies, it checks the roles its `openapi_extra["x-roles"]` declares itself (a RawRoute that
declares none is refused at start-up). OpenAPI still comes from `response_model` and
`openapi_extra`; errors raised inside go through the app's exception handlers as usual.
"""

from fastapi import Request
from fastapi.routing import APIRoute


class RawRoute(APIRoute):
    def get_route_handler(self):
        roles = (self.openapi_extra or {}).get("x-roles")
        if roles is None:
            raise RuntimeError(f"RawRoute {self.path} declares no roles: use access.allowed(...)")
        endpoint = self.endpoint
        if not roles:
            return endpoint

        async def checked(request: Request):
            request.app.state.keys.check(request, roles)
            return await endpoint(request)

        return checked
