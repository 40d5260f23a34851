"""Routes that skip FastAPI's per-request machinery, for the hot path.

A RawRoute endpoint takes the Request and returns a Response itself. It skips parameter solving,
response re-validation and the per-request exit stacks that dependencies with `yield` need (it has
none); its errors go up to the app's exception handlers as any route's do. On this machine that
saves about 80 µs a request, several times the model's arithmetic (docs/BENCHMARKS.md). Since it
skips dependencies, it checks the roles its `openapi_extra["x-roles"]` declares itself (a RawRoute
that declares none is refused at start-up). OpenAPI still comes from `response_model` and
`openapi_extra`.
"""

from fastapi import Request
from fastapi.routing import APIRoute

from service.http.services import services


class RawRoute(APIRoute):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        handler = self.get_route_handler()

        async def app(scope, receive, send):
            response = await handler(Request(scope, receive, send))
            await response(scope, receive, send)

        self.app = app

    def get_route_handler(self):
        roles = (self.openapi_extra or {}).get("x-roles")
        if roles is None:
            raise RuntimeError(f"RawRoute {self.path} declares no roles: use access.allowed(...)")
        endpoint = self.endpoint
        if not roles:
            return endpoint

        async def checked(request: Request):
            services(request).keys.check(request.scope["headers"], roles)
            return await endpoint(request)

        return checked
