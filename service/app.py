"""The FastAPI application: start-up loads the model once, migrates the store, warms the cache."""

import gc
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from models.api import Model
from service import store
from service.db import make_engine, session_factory
from service.errors import ServiceError, handle
from service.migrate import upgrade_to_head
from service.routes import adapt, health, predict, users
from service.runtime import Runtime
from service.settings import Settings


class BodyLimit:
    """Answer 413 to a body over the limit, by its Content-Length or as it streams in."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            return await self._reject(send)
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise _TooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._reject(send)

    async def _reject(self, send):
        response = JSONResponse(
            {"error": "body_too_large", "message": f"request body over {self.max_bytes} bytes: send fewer rows"},
            status_code=413,
        )
        await response({"type": "http"}, None, send)


class _TooLarge(Exception):
    pass


async def _validation_error(_request, exc: RequestValidationError):
    first = exc.errors()[0]
    loc = first["loc"][1:] if first["loc"][:1] == ("body",) else first["loc"]
    field = ".".join(str(p) for p in loc) or "body"  # a body that is not JSON at all has no location
    return JSONResponse(
        {
            "error": "bad_input",
            "field": field,
            "message": f"{field}: {first['msg']}",
            "errors": jsonable_encoder(exc.errors()),
        },
        status_code=422,
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        engine = make_engine(settings.database_url)
        upgrade_to_head(engine)
        runtime = Runtime(Model(settings.checkpoint), settings.torch_threads, settings.blas_threads)
        app.state.settings, app.state.engine, app.state.runtime = settings, engine, runtime
        app.state.read_sessions = session_factory(engine)
        app.state.write_sessions = session_factory(engine, write=True)
        with app.state.read_sessions() as session:
            for row in store.all_current(session):
                runtime.remember(row)
        # Everything loaded so far lives as long as the process. Freezing it keeps the collector's
        # full passes from walking torch's and the model's objects: they cost /adapt 150 ms spikes.
        gc.freeze()
        yield
        engine.dispose()

    app = FastAPI(
        title="fastadapt",
        version="0.1.0",
        summary="Next-position prediction for physical human-robot interaction, adapted to each user.",
        lifespan=lifespan,
    )
    app.add_exception_handler(ServiceError, handle)
    app.add_exception_handler(RequestValidationError, _validation_error)
    # /predict first: routers are matched in order, and every router tried costs the hot path.
    for r in (predict.router, adapt.router, users.router, health.router):
        app.include_router(r)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    return app
