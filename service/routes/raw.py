"""Routes that skip FastAPI's per-request parameter solving, for the hot path.

A RawRoute endpoint takes the Request and returns a Response itself. On this machine that saves
about 80 µs a request, several times the model's arithmetic (docs/BENCHMARKS.md). OpenAPI still comes
from `response_model` and `openapi_extra=documented_body(...)`; errors raised inside go through the
app's exception handlers as usual.
"""

from typing import TypeVar

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


class RawRoute(APIRoute):
    def get_route_handler(self):
        return self.endpoint


def documented_body(model: type[BaseModel]) -> dict:
    """`openapi_extra` that documents `model` as the JSON body, nested models written out in place
    (pydantic's `#/$defs/...` references would not resolve inside the OpenAPI document)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def inline(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(defs[node["$ref"].rsplit("/", 1)[1]])
            return {k: inline(v) for k, v in node.items()}
        return [inline(v) for v in node] if isinstance(node, list) else node

    return {"requestBody": {"required": True, "content": {"application/json": {"schema": inline(schema)}}}}


async def parse_body(request: Request, model: type[M]) -> M:
    return validate_body(await request.body(), model)


def validate_body(raw: bytes, model: type[M]) -> M:
    """Validate a JSON body with pydantic straight from the bytes: the same rules and the same
    422s as a FastAPI body parameter, without decoding it with `json` first."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as e:
        errors = [{**err, "loc": ("body", *err["loc"])} for err in e.errors(include_url=False, include_input=False)]
        raise RequestValidationError(errors) from None
