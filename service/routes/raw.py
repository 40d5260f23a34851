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
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": model.model_json_schema()}}}}


async def parse_body(request: Request, model: type[M]) -> M:
    """Validate the JSON body with pydantic straight from the bytes: the same rules and the same
    422s as a FastAPI body parameter."""
    try:
        return model.model_validate_json(await request.body())
    except ValidationError as e:
        errors = [{**err, "loc": ("body", *err["loc"])} for err in e.errors(include_url=False, include_input=False)]
        raise RequestValidationError(errors) from None
