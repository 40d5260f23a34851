"""Each route's body limit: over it, 413 before the body is read (or as a chunked one streams in)."""

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import BodyTooLarge
from service.http.errors import error_response


class RouteLimits:
    """The body limit of each path: its own, else its longest prefix's (keys ending in `/`), else
    the default."""

    def __init__(self, limits: dict[str, int], default: int):
        self.limits, self.default = limits, default
        # The prefixes, longest first, found once: every request looks them up.
        self.prefixes = sorted((p for p in limits if p.endswith("/")), key=len, reverse=True)

    def limit(self, path: str) -> int:
        if path in self.limits:
            return self.limits[path]
        return next((self.limits[p] for p in self.prefixes if path.startswith(p)), self.default)


class BodyLimit:
    """Answer 413 to a body over its route's limit, by its Content-Length or, for a chunked body,
    as it streams in."""

    def __init__(self, app: ASGIApp, limits: dict[str, int], default: int):
        self.app, self.limit = app, RouteLimits(limits, default).limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        max_bytes = self.limit(scope["path"])
        length = None
        for k, v in scope["headers"]:
            if k == b"content-length":
                length = v
                break
        if length is not None and length.isdigit():
            if int(length) > max_bytes:
                return await self._reject(send, max_bytes, scope["path"])
            return await self.app(scope, receive, send)  # the server reads no more than Content-Length
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > max_bytes:
                raise _TooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._reject(send, max_bytes, scope["path"])

    async def _reject(self, send: Send, max_bytes: int, path: str) -> None:
        fewer = "plans, steps or recent rows" if "horizon" in path or "forecast" in path else "rows"
        await error_response(BodyTooLarge(max_bytes, fewer), path=path)({"type": "http"}, _nothing, send)


async def _nothing() -> Message:  # a refusal answers without reading the body
    return {"type": "http.disconnect"}


class _TooLarge(Exception):
    pass


def document_limits(spec: dict, limits: dict[str, int], default: int) -> dict:
    """Each operation with a body states its limit (`x-max-body-bytes`; over it, 413)."""
    lookup = RouteLimits(limits, default)
    for path, operations in spec["paths"].items():
        for operation in operations.values():
            if "requestBody" in operation:
                operation["x-max-body-bytes"] = lookup.limit(path)
    return spec
