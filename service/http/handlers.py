"""The app's exception handlers: every error leaves as the API's {error, message} body, built by
service/http/errors.py."""

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DisconnectionError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException
from starlette.routing import Match

from service import metrics
from service.errors import Internal, MethodNotAllowed, NotFound, ServiceError, StoreUnavailable
from service.http import observe
from service.http.errors import error_response, handle, validation_body

log = logging.getLogger("fastadapt")
STORE_DOWN = (OperationalError, InterfaceError, DisconnectionError, PoolTimeout)
METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


async def _validation_error(_request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(validation_body(list(exc.errors())), status_code=422)


async def _http_error(request: Request, exc: Exception) -> Response:
    """The router's own 404 and 405; a 405's Allow header lists the methods of every route on the
    path, not only of the first one matched."""
    assert isinstance(exc, HTTPException)
    if exc.status_code == 405:
        routes = request.app.router.routes
        methods = [
            m for m in METHODS if any(r.matches({**request.scope, "method": m})[0] == Match.FULL for r in routes)
        ]
        allow = ", ".join(methods)
        error = MethodNotAllowed(f"{request.method} is not allowed here: use {allow}")
        return error_response(error, {**(exc.headers or {}), "Allow": allow}, request.url.path)
    if exc.status_code == 404:
        return error_response(NotFound(f"no route {request.method} {request.url.path}"), exc.headers, request.url.path)
    body = {"error": "http_error", "message": str(exc.detail)}  # no route raises others; kept general
    return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)


async def _store_down(request: Request, exc: Exception) -> Response:
    metrics.STORE_ERRORS.labels("request").inc()
    log.warning(
        "store unavailable on %s %s (%s), request %s",
        request.method,
        request.url.path,
        type(exc).__name__,
        observe.request_id(request),
    )
    return error_response(StoreUnavailable(), path=request.url.path)


async def _unexpected(request: Request, exc: Exception) -> Response:
    rid = observe.request_id(request)
    log.error("unexpected %s on %s, request %s", type(exc).__name__, request.url.path, rid)
    return error_response(Internal("unexpected server error", request_id=rid), path=request.url.path)


def install(app: FastAPI) -> None:
    app.add_exception_handler(ServiceError, handle)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(HTTPException, _http_error)
    for exc in STORE_DOWN:
        app.add_exception_handler(exc, _store_down)
    app.add_exception_handler(Exception, _unexpected)
