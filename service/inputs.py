"""What a request body may hold, checked before anything is computed or stored.

Strict JSON (numbers are numbers, no duplicate keys, content-type application/json), the model's
row widths, the row counts of the settings, and a range for every number derived from the model's
own normalization: each group's values must lie within ±(|mean| + RANGE_SDS · sd), the largest over
its columns. Beyond that an input is not a measurement (and float32 arithmetic would overflow).
The OpenAPI document states all of it (`document`).
"""

import re
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from models import checkpoint
from models.contract import GROUPS, INPUTS, width_of
from service.errors import BadInput, UnsupportedMediaType

M = TypeVar("M", bound=BaseModel)
RANGE_SDS = 1000.0
# The tokens that matter for duplicate keys: every JSON string (a key when a colon follows) and the
# braces. Strings are matched whole, so a brace inside one is not taken for an object.
JSON_TOKEN = re.compile(rb'"((?:[^"\\]|\\.)*)"(\s*:)?|[{}]')


@dataclass(frozen=True, eq=False)
class InputContract:
    dims: dict[str, int]  # state, robot, human
    bounds: dict[str, float]  # per group, next_human included
    min_support: int
    max_support: int
    max_batch: int
    joined_bound: np.ndarray  # the bound of each column of /predict's joined row

    @classmethod
    def of(cls, normalization: dict, dims: dict[str, int], settings) -> "InputContract":
        mean, sd = normalization["mean"], normalization["std"]
        bound = {g: float(np.max(np.abs(mean[g]) + RANGE_SDS * np.asarray(sd[g]))) for g in INPUTS}
        bound["next_human"] = bound["human"]
        joined = np.concatenate([np.full(dims[g], bound[g]) for g in INPUTS])
        return cls(dict(dims), bound, settings.min_support, settings.max_support, settings.max_batch, joined)

    @classmethod
    def of_checkpoint(cls, stem, settings) -> "InputContract":
        """From the checkpoint's JSON alone (dims and normalization; the weights are not read)."""
        doc = checkpoint.describe(stem)
        n = doc["net"]
        dims = {"state": n["state_dim"], "robot": n["robot_dim"], "human": n["human_dim"]}
        return cls.of(doc["normalization"], dims, settings)

    def rows(self, field: str, values: list, group: str, n_rows: int) -> np.ndarray:
        """A JSON array as n_rows float32 rows of the model's width for `group`, or a 422 naming the field."""
        width = width_of(group, self.dims)
        try:
            a = np.asarray(values, dtype=np.float64)
        except (ValueError, TypeError):
            raise BadInput(field, "must be a rectangular array of numbers") from None
        if a.shape != ((n_rows, width) if n_rows >= 0 else (width,)):
            want = [n_rows, width] if n_rows >= 0 else [width]
            raise BadInput(field, f"expected shape {want}, got {list(a.shape)}")
        self._in_range(field, group, a)
        return a.astype(np.float32)

    def row(self, state: list, robot: list, human: list) -> np.ndarray:
        """/predict's one input row [state, robot, human], checked and joined."""
        for group, values in zip(INPUTS, (state, robot, human), strict=True):
            if len(values) != self.dims[group]:
                raise BadInput(group, f"expected shape [{self.dims[group]}], got [{len(values)}]")
        x = np.array(state + robot + human)  # float64: checked before the cast can overflow
        if not (np.abs(x) <= self.joined_bound).all():
            for group, values in zip(INPUTS, (state, robot, human), strict=True):
                self._in_range(group, group, np.asarray(values))
        return x.astype(np.float32)

    def _in_range(self, field: str, group: str, a: np.ndarray) -> None:
        b = self.bounds[group]
        if not (np.abs(a) <= b).all():  # NaN fails this too
            raise BadInput(field, f"values must lie within ±{b:.6g} (the model's range for {group})")

    def document(self, spec: dict, bodies: dict[str, str]) -> dict:
        """Write widths, row counts and ranges into the request bodies of `spec` ({path: kind})."""
        for path, kind in bodies.items():
            schema = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
            props = schema["properties"]
            if kind == "adapt":
                for g in GROUPS:
                    _rows(props["support"]["properties"][g], self, g, self.min_support, self.max_support)
                props["support"]["properties"]["episode"]["anyOf"][0].update(
                    minItems=self.min_support, maxItems=self.max_support
                )
                continue
            for g in INPUTS:
                if kind == "batch":
                    _rows(props[g], self, g, 1, self.max_batch)
                else:
                    _row(props[g], self, g)
                _rows(props["recent"]["anyOf"][0]["properties"][g], self, g, 0, self.max_batch)
        return spec


def _row(node: dict, c: InputContract, group: str) -> None:
    w, b = width_of(group, c.dims), c.bounds[group]
    node.update(minItems=w, maxItems=w)
    node["items"].update(minimum=-b, maximum=b)


def _rows(node: dict, c: InputContract, group: str, lo: int, hi: int) -> None:
    node.update(minItems=lo, maxItems=hi)
    _row(node["items"], c, group)


def parse_json(content_type: str, raw: bytes, model: type[M]) -> M:
    """Validate a JSON body with pydantic straight from the bytes: the same rules and the same
    422s as a FastAPI body parameter, without decoding it with `json` first."""
    media = content_type
    if media.split(";", 1)[0].strip().lower() != "application/json":
        raise UnsupportedMediaType(media)
    _no_duplicate_keys(raw)
    try:
        return model.model_validate_json(raw)
    except ValidationError as e:
        errors = [{**err, "loc": ("body", *err["loc"])} for err in e.errors(include_url=False, include_input=False)]
        raise RequestValidationError(errors) from None


def _no_duplicate_keys(raw: bytes) -> None:
    """JSON parsers keep the last of two equal keys of an object; we refuse them (per object, so
    `recent.state` and `state` are different keys)."""
    objects: list[set[bytes]] = []
    for m in JSON_TOKEN.finditer(raw):
        token = m.group(0)
        if token == b"{":
            objects.append(set())
        elif token == b"}":
            if objects:
                objects.pop()
        elif m.group(2) is not None and objects:
            key = m.group(1)
            if key in objects[-1]:
                raise BadInput(
                    key.decode("utf-8", "replace"), "appears twice in an object of the body: send each key once"
                )
            objects[-1].add(key)


async def parse_body(request: Request, model: type[M]) -> M:
    return parse_json(request.headers.get("content-type", ""), await request.body(), model)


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
