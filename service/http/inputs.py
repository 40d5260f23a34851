"""What a request body may hold, checked before anything is computed or stored.

Strict JSON (numbers are numbers, no duplicate keys, content-type application/json), the model's
row widths, the row counts of the settings, and a range for every number derived from the model's
own normalization: each group's values must lie within ±(|mean| + RANGE_SDS · sd), the largest over
its columns. Beyond that an input is not a measurement (and float32 arithmetic would overflow).
The OpenAPI document states all of it (`document`).
"""

import json
import re
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
from fastapi import Request
from pydantic import BaseModel, ValidationError

from models.contract import GROUPS, INPUTS, width_of
from service.domain.runtime import Models
from service.errors import BadInput, InvalidBody, UnsupportedMediaType
from service.http.errors import invalid_body
from service.http.schemas import MAX_GAIN, PredictBatchRequest, PredictHorizonRequest, StreamRow
from service.settings import Settings

M = TypeVar("M", bound=BaseModel)
RANGE_SDS = 1000.0
# The body scan's tokens: a JSON string (a key when a colon follows) or a brace, after a run of
# anything else (numbers, commas, brackets), which the possessive class skips in C. Strings are
# matched whole, so a brace inside one is not taken for an object.
TOKEN = re.compile(rb'[^"{}]*+(?:"([^"\\]*+(?:\\.[^"\\]*+)*+)"(\s*+:)?|([{}]))')
# Every body of this API is a few objects of arrays of numbers: its valid bodies have under 40
# strings and braces and nest objects 3 deep. Past these bounds a body is refused at once.
MAX_TOKENS = 256
MAX_DEPTH = 8


@dataclass(frozen=True, eq=False)
class InputContract:
    dims: dict[str, int]  # state, robot, human
    bounds: dict[str, float]  # per group, next_human included
    min_support: int
    max_support: int
    max_batch: int
    max_recent: int
    joined_bound: np.ndarray  # the bound of each column of /predict's joined row
    max_horizon: int = 100
    max_plans: int = 32
    # The highest stiffness, damping and force limit a plan may have: those the plan forecaster was
    # trained on (a forecast past them is an extrapolation no data backs), else the schema's.
    max_gains: tuple[float, float, float] = (MAX_GAIN, MAX_GAIN, MAX_GAIN)

    _joined_bounds: tuple[float, ...] = field(init=False, repr=False)  # joined_bound as Python floats

    def __post_init__(self) -> None:  # the same bounds as Python floats, for /predict's row check
        object.__setattr__(self, "_joined_bounds", tuple(self.joined_bound.tolist()))

    @classmethod
    def of(cls, models: Models, settings: Settings) -> "InputContract":
        """The served model's ranges (its training statistics), and the plan forecaster's limits
        where one is served: the gains it was trained on, the steps its regions are calibrated for."""
        model, forecaster = models.model, models.horizon
        mean, sd = model.info["normalization"]["mean"], model.info["normalization"]["std"]
        bound = {g: float(np.max(np.abs(mean[g]) + RANGE_SDS * np.asarray(sd[g]))) for g in INPUTS}
        bound["next_human"] = bound["human"]
        dims = model.dims
        joined = np.concatenate([np.full(dims[g], bound[g]) for g in INPUTS])
        gains = forecaster.info["stats"]["gains_max"] if forecaster is not None else None
        return cls(
            dict(dims),
            bound,
            settings.min_support,
            settings.max_support,
            settings.max_batch,
            settings.max_recent,
            joined,
            min(settings.max_horizon, forecaster.max_steps) if forecaster else settings.max_horizon,
            settings.max_plans,
            tuple(gains) if gains else (MAX_GAIN,) * 3,
        )

    def rows(self, field: str, values: list | np.ndarray, group: str, n_rows: int) -> np.ndarray:
        """A JSON array as n_rows float32 rows of the model's width for `group`, or a 422 naming the field."""
        width = width_of(group, self.dims)
        try:
            a = np.asarray(values, dtype=np.float64)
        except (ValueError, TypeError):
            raise BadInput(field, "must be a rectangular array of numbers") from None
        if n_rows == 0 and a.shape == (0,):  # `[]`: no rows (`recent` at an episode's start)
            a = a.reshape(0, width)
        if a.shape != ((n_rows, width) if n_rows >= 0 else (width,)):
            want = [n_rows, width] if n_rows >= 0 else [width]
            raise BadInput(field, f"expected shape {want}, got {list(a.shape)}")
        self.check_range(field, group, a)
        return a.astype(np.float32)

    def row(self, state: list, robot: list, human: list) -> np.ndarray:
        """/predict's one input row [state, robot, human], checked and joined."""
        for group, values in zip(INPUTS, (state, robot, human), strict=True):
            if len(values) != self.dims[group]:
                raise BadInput(group, f"expected shape [{self.dims[group]}], got [{len(values)}]")
        x = state + robot + human
        # Python floats compared one by one: for a 16-number row that is faster than building and
        # reducing numpy arrays (the hot path's largest cost after the model). NaN fails it too.
        for v, bound in zip(x, self._joined_bounds, strict=True):
            if not -bound <= v <= bound:
                for group, values in zip(INPUTS, (state, robot, human), strict=True):
                    self.check_range(group, group, np.asarray(values))
        return np.array(x, np.float32)  # checked first, so the cast cannot overflow

    def joined(self, prefix: str, body, n_rows: int) -> np.ndarray:
        """The body's state, robot and human arrays (n_rows each) checked and joined as float32 rows."""
        rows = [self.rows(f"{prefix}{k}", getattr(body, k), k, n_rows=n_rows) for k in INPUTS]
        return np.concatenate(rows, 1)

    def recent(self, recent) -> np.ndarray | None:
        """`recent`'s rows, checked like the others and joined; checked whatever the model, so what
        the schema states is what every server enforces."""
        if recent is None:
            return None
        n = len(recent.state)
        if n > self.max_recent:
            raise BadInput("recent.state", f"at most {self.max_recent} rows (a model reads its last window - 1)")
        return self.joined("recent.", recent, n)

    def batch(self, body) -> tuple[np.ndarray, np.ndarray | None]:
        """/predict/batch's rows and its `recent` rows, checked and joined."""
        n = len(body.state)
        if not 1 <= n <= self.max_batch:
            raise BadInput("state", f"needs 1 to {self.max_batch} rows, got {n}")
        return self.joined("", body, n), self.recent(body.recent)

    @property
    def horizon_body_bytes(self) -> int:
        """The largest /predict/horizon body these limits admit, with room: every number in 32
        bytes (orjson writes a float32 in under 16), and 64 KiB for the row, the keys and spaces."""
        numbers = self.max_plans * self.max_horizon * self.dims["human"] + self.max_recent * sum(self.dims.values())
        return 64 * 1024 + 32 * numbers

    @property
    def horizon_tokens(self) -> int:
        """The strings and braces a horizon body may hold: a plan adds 9 (its keys and objects)."""
        return MAX_TOKENS + 12 * self.max_plans

    def plans(self, body, field: str = "") -> tuple[np.ndarray, np.ndarray, bool] | None:
        """A horizon request's plan or plans: references (K, T, dh) float32, gains (K, 3) and whether
        one plan was sent (answered unbatched); None where the body has neither."""
        if body.plan is not None and body.plans is not None:
            raise BadInput(f"{field}plans", "send `plan` or `plans`, not both")
        if body.plan is None and body.plans is None:
            return None
        plans = [body.plan] if body.plan is not None else body.plans
        name = f"{field}plan" if body.plan is not None else f"{field}plans"
        if not 1 <= len(plans) <= self.max_plans:
            raise BadInput(name, f"needs 1 to {self.max_plans} plans, got {len(plans)}")
        t = len(plans[0].reference)
        if not 1 <= t <= self.max_horizon:
            raise BadInput(f"{name}.reference", f"needs 1 to {self.max_horizon} steps, got {t}")
        refs = _stacked([p.reference for p in plans], (len(plans), t, self.dims["human"]), self.bounds["human"])
        if refs is None:  # some plan is wrong: found plan by plan, for the error that names it
            for i, p in enumerate(plans):
                where = f"{name}.reference" if body.plan is not None else f"{name}[{i}].reference"
                if len(p.reference) != t:
                    why = f"every plan has the same T steps: the first has {t}, this one {len(p.reference)}"
                    raise BadInput(where, why)
                self.rows(where, p.reference, "human", t)
            raise BadInput(name, "the references are not numbers within the hand's range")  # a plan above said which
        gains = np.array([[p.gains.stiffness, p.gains.damping, p.gains.force_limit] for p in plans], np.float32)
        self.check_gains(name if body.plan is not None else f"{name}[{{}}]", gains)
        return refs.astype(np.float32), gains, body.plan is not None

    def plan_tensors(self, reference: np.ndarray | None, gains: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Plans sent as arrays (the Open Inference Protocol): references (K, T, dh) and gains (K, 3),
        held to the bounds of `plans`."""
        if reference is None or gains is None:
            raise BadInput("reference" if reference is None else "gains", "a required input of the forecast model")
        dh = self.dims["human"]
        if reference.ndim != 3 or reference.shape[2] != dh:
            raise BadInput("reference", f"expected shape [K, T, {dh}], got {list(reference.shape)}")
        k, t = reference.shape[:2]
        if not 1 <= k <= self.max_plans:
            raise BadInput("reference", f"needs 1 to {self.max_plans} plans, got {k}")
        if not 1 <= t <= self.max_horizon:
            raise BadInput("reference", f"needs 1 to {self.max_horizon} steps, got {t}")
        self.check_range("reference", "human", reference)
        if gains.shape != (k, 3):
            got = list(gains.shape)
            raise BadInput("gains", f"expected shape [{k}, 3] (stiffness, damping, force_limit), got {got}")
        self.check_gains("", gains)
        return reference.astype(np.float32), gains.astype(np.float32)

    def check_gains(self, plan: str, gains: np.ndarray) -> None:
        """Gains (K, 3) within 0 and `max_gains`; else a 422 naming the first bad plan's gains
        (`plan` the field of a plan, `{}` where its index goes; empty: the tensor `gains`)."""
        ok = ((gains >= 0) & (gains <= np.asarray(self.max_gains))).all(1)  # NaN fails this too
        if not ok.all():
            most = ", ".join(f"{g:.6g}" for g in self.max_gains)
            field = f"{plan.format(int(np.argmin(ok)))}.gains" if plan else "gains"
            raise BadInput(
                field, f"stiffness, damping and force_limit lie within 0 and {most} (the forecaster's training)"
            )

    def check_support_rows(self, n: int) -> None:
        if not self.min_support <= n <= self.max_support:
            raise BadInput("support.state", f"needs {self.min_support} to {self.max_support} rows, got {n}")

    def check_range(self, field: str, group: str, a: np.ndarray) -> None:
        b = self.bounds[group]
        if not (np.abs(a) <= b).all():  # NaN fails this too
            raise BadInput(field, f"values must lie within ±{b:.6g} (the model's range for {group})")

    def document(self, spec: dict, bodies: dict[str, str]) -> dict:
        """Write widths, row counts and ranges into the request bodies of `spec` ({path: kind})."""
        for path, kind in bodies.items():
            if path in spec["paths"]:  # else a route of another plane
                self.limit(spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"], kind)
        return spec

    def limit(self, schema: dict, kind: str) -> dict:
        """Write widths, row counts and ranges into a body's JSON Schema: `kind` adapt, batch, or
        one row (with `plan` and `plans` where the body has them, and `recent`)."""
        props = schema["properties"]
        if kind == "adapt":
            for g in GROUPS:
                _rows(props["support"]["properties"][g], self, g, self.min_support, self.max_support)
            props["support"]["properties"]["episode"]["anyOf"][0].update(
                minItems=self.min_support, maxItems=self.max_support
            )
            _same_rows(props["support"], [*GROUPS, "episode"], "a 422 names the first that differs")
            return schema
        if "plans" in props:
            plans = props["plans"]["anyOf"][0]
            for plan in (props["plan"]["anyOf"][0], plans["items"]):
                _rows(plan["properties"]["reference"], self, "human", 1, self.max_horizon)
                for name, most in zip(("stiffness", "damping", "force_limit"), self.max_gains, strict=True):
                    plan["properties"]["gains"]["properties"][name]["maximum"] = most
            plans.update(minItems=1, maxItems=self.max_plans)
            plans["description"] = f"{plans.get('description', '')} (all of one T)".strip()
        for g in INPUTS:
            if kind == "batch":
                _rows(props[g], self, g, 1, self.max_batch)
            else:
                _row(props[g], self, g)
            if "recent" in props:
                _rows(props["recent"]["anyOf"][0]["properties"][g], self, g, 0, self.max_recent)
        if "recent" in props:
            _same_rows(props["recent"]["anyOf"][0], INPUTS, "a 422 names the first that differs")
        if kind == "batch":
            _same_rows(schema, INPUTS, "a 422 names the first that differs")
        return schema


def _same_rows(node: dict, names, then: str) -> None:
    """A rule JSON Schema cannot state: parallel arrays of one length, in the object's description."""
    rule = f"{', '.join(f'`{n}`' for n in names)} have one entry per row: the same length ({then})."
    node["description"] = f"{node['description']} {rule}" if node.get("description") else rule


def _row(node: dict, c: InputContract, group: str) -> None:
    w, b = width_of(group, c.dims), c.bounds[group]
    node.update(minItems=w, maxItems=w)
    node["items"].update(minimum=-b, maximum=b)


def _rows(node: dict, c: InputContract, group: str, lo: int, hi: int) -> None:
    node.update(minItems=lo, maxItems=hi)
    _row(node["items"], c, group)


def parse_json(content_type: str, raw: bytes, model: type[M], max_tokens: int = MAX_TOKENS) -> M:
    """Validate a JSON body with pydantic straight from the bytes: the same rules and the same
    422s as a FastAPI body parameter, and no key twice in an object. Time linear in the size,
    whatever the body: past `max_tokens` strings it is refused before parsing, pydantic's parser
    has a nesting limit and its lists stop at their first bad item."""
    media = content_type
    if media.split(";", 1)[0].strip().lower() != "application/json":
        raise UnsupportedMediaType(media)
    quotes = raw.count(b'"')
    if quotes > 2 * max_tokens:
        raise BadInput("body", f"over {max_tokens} strings: this API's bodies are arrays of numbers")
    try:
        body = model.model_validate_json(raw)
    except ValidationError as e:
        errors = [{**err, "loc": ("body", *err["loc"])} for err in e.errors(include_url=False, include_input=False)]
        raise invalid_body(errors) from None
    # A valid body with no escape and as many strings as its keys and string values holds each
    # key once (counting quotes runs in C); otherwise the scan finds what is written twice. A body
    # model of the hot path may count its own (`strings_written`), faster than the general walk.
    written = body.strings_written() if hasattr(body, "strings_written") else _strings(body)
    if b"\\" in raw or quotes != 2 * written:
        scan_keys(raw, max_tokens)
    return body


def _strings(body: BaseModel) -> int:
    """The strings of `body` written with each key once: its keys and string values (the API's
    arrays hold numbers only; its dicts map names to scalars)."""
    n = 0
    for name in body.model_fields_set:
        value = getattr(body, name)
        n += 1
        if isinstance(value, str):
            n += 1
        elif isinstance(value, BaseModel):
            n += _strings(value)
        elif isinstance(value, list):
            if value and isinstance(value[0], BaseModel):  # a list of plans, of tensors
                n += sum(map(_strings, value))
        elif isinstance(value, dict):  # parameters: each key once, and string values
            n += len(value) + sum(isinstance(v, str) for v in value.values())
    return n


def scan_keys(raw: bytes, max_tokens: int = MAX_TOKENS) -> None:
    """Refuse two equal keys in one object (JSON parsers keep the last), compared as decoded, so
    `user\\u005fid` is `user_id`; per object, so `recent.state` and `state` differ. Refuse bodies
    past `max_tokens` strings and braces or MAX_DEPTH nested objects. Stops at the first string that
    does not end (the JSON parser then names the error)."""
    objects: list[set[str]] = []
    pos, end = 0, len(raw)
    for _ in range(max_tokens):
        m = TOKEN.match(raw, pos)
        if m is None:
            return
        pos = m.end()
        if m.group(3) == b"{":
            if len(objects) == MAX_DEPTH:
                raise BadInput("body", f"objects nested over {MAX_DEPTH} deep: this API's bodies nest 3")
            objects.append(set())
        elif m.group(3) == b"}":
            if objects:
                objects.pop()
        elif m.group(2) is not None and objects:
            key = _decoded(m.group(1))
            if key in objects[-1]:
                raise BadInput(key, "appears twice in an object of the body: send each key once")
            objects[-1].add(key)
    if TOKEN.match(raw, pos) is not None and pos < end:
        raise BadInput("body", f"over {max_tokens} strings and objects: this API's bodies are arrays of numbers")


def _decoded(key: bytes) -> str:
    if b"\\" not in key:
        return key.decode("utf-8", "replace")
    try:
        return json.loads(b'"' + key + b'"')
    except ValueError:  # a bad escape: the JSON parser refuses the body next
        return key.decode("utf-8", "replace")


def batch_body(contract: InputContract, content_type: str, raw: bytes):
    """A /predict/batch body → (user id, rows, recent rows or None), checked."""
    body = parse_json(content_type, raw, PredictBatchRequest)
    return (body.user_id, *contract.batch(body))


def _stacked(rows: list, shape: tuple[int, ...], bound: float) -> np.ndarray | None:
    """K plans' references as one array in one conversion (K conversions of T rows cost a K = 16
    forecast a quarter of a millisecond), or None where any is not of `shape` or within ±bound."""
    try:
        a = np.asarray(rows, dtype=np.float64)
    except (ValueError, TypeError):
        return None
    return a if a.shape == shape and (np.abs(a) <= bound).all() else None  # NaN fails this too


def horizon_body(contract: InputContract, content_type: str, raw: bytes):
    """A /predict/horizon body → (user id, row, recent rows or None, references, gains, whether one
    plan was sent), checked."""
    body = parse_json(content_type, raw, PredictHorizonRequest, contract.horizon_tokens)
    x = contract.row(body.state, body.robot, body.human)
    recent = contract.recent(body.recent)
    plans = contract.plans(body)
    if plans is None:
        raise BadInput("plan", "send a plan (or `plans`, a list of them)")
    return (body.user_id, x, recent, *plans)


def stream_text(contract: InputContract, raw: bytes):
    """A stream's text message → (its checked row, its plans as contract.plans gives them or None)."""
    try:  # the API's own strict parsing: no duplicate keys, no coercion
        row = parse_json("application/json", raw, StreamRow, contract.horizon_tokens)
    except InvalidBody as e:
        raise BadInput(e.detail["field"], e.message.split(": ", 1)[-1]) from None
    return contract.row(row.state, row.robot, row.human), contract.plans(row)


async def parse_body(request: Request, model: type[M]) -> M:
    return parse_json(request.headers.get("content-type", ""), await request.body(), model)


def documented_body(model: type[BaseModel]) -> dict:
    """`openapi_extra` that documents `model` as the JSON body."""
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": inlined_schema(model)}}}}


def inlined_schema(model: type[BaseModel]) -> dict:
    """`model`'s JSON Schema with its nested models written out in place (pydantic's `#/$defs/...`
    references would not resolve inside the OpenAPI or AsyncAPI document)."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def inline(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(defs[node["$ref"].rsplit("/", 1)[1]])
            return {k: inline(v) for k, v in node.items()}
        return [inline(v) for v in node] if isinstance(node, list) else node

    return inline(schema)
