"""The Python client of the fastadapt API, sync (`Client`) and async (`AsyncClient`), on httpx, and
the streaming route on the `websockets` library.

Every documented error is an exception of clients.errors. Connections are reused (one httpx pool
per client). Calls that are safe to repeat are retried with exponential back-off on a lost
connection and on 502/503/504: reads, predictions, and /adapt, which always carries an
Idempotency-Key (the client makes one per call), so a retry can never make a second version.
Deletes and re-adaptations are not retried. Timeouts are set per kind of call (`Timeouts`).
"""

import asyncio
import functools
import inspect
import json
import struct
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np

from clients.errors import StreamClosed, error_for

RETRY_STATUS = {502, 503, 504}
ANSWER_HEADER = struct.Struct("<IIB3x8s")  # the binary stream answer's header (docs/OPERATIONS.md, "Streaming")
REGION = 2  # its flag: the answer ends with a region (float32 radius, float32 level)
SUPPORT_HEADER = struct.Struct("<4sIHHHBB")  # the binary support's header (docs/OPERATIONS.md, "Binary support")
SUPPORT_MEDIA = "application/vnd.fastadapt.support"
# A stream's error answers, as the HTTP status the same error has on the routes (bad input: 422).
STREAM_ERROR_STATUS = {"no_forecasts": 501, "restarting": 503, "busy": 503}


@dataclass(frozen=True)
class Timeouts:
    connect: float = 2.0
    predict: float = 2.0  # a control loop would rather fail fast than wait
    adapt: float = 60.0  # up to 10,000 rows
    read: float = 10.0  # everything else


@dataclass(frozen=True)
class Region:
    """How sure a prediction is: the next position lies within `radius` (raw units) of it with
    probability `level` (docs/OPERATIONS.md, "Regions")."""

    level: float
    radius: float


@dataclass(frozen=True)
class Prediction:
    next_human: list  # [x, y], or rows of them for a batch
    embedding_version: int
    model_version: str
    switched: bool = False  # streams: the person was re-registered and this answer uses the new one
    seq: int | None = None  # streams: the message's number on the connection
    region: Region | None = None  # None where the answering model has no calibration


@dataclass(frozen=True)
class Plan:
    """The guidance the robot plans: `reference` (T rows of the human width), the reference at this
    step and each of the next T - 1, and the spring-damper's gains (docs/OPERATIONS.md,
    "Forecasts over a horizon")."""

    reference: list
    stiffness: float
    damping: float
    force_limit: float

    def body(self) -> dict:
        gains = {"stiffness": self.stiffness, "damping": self.damping, "force_limit": self.force_limit}
        return {"reference": _rows(self.reference), "gains": {k: float(v) for k, v in gains.items()}}


@dataclass(frozen=True)
class Forecast:
    positions: list  # T rows [x, y] for one plan, K lists of T rows for several
    velocities: list
    embedding_version: int
    model_version: str  # the model that forecast
    # How sure it is: {"level": p, "radius": [T radii]}: the hand at step k lies within radius[k] of
    # positions[k] with probability p; None where the model that forecast is not calibrated.
    region: dict | None = None


def _plans_body(plan, plans) -> dict:
    if (plan is None) == (plans is None):
        raise ValueError("give a plan or plans (a list of Plan), one of the two")
    return {"plan": plan.body()} if plan is not None else {"plans": [p.body() for p in plans]}


def _forecast(body: dict) -> Forecast:
    version = body.get("forecast_model_version", body["model_version"])
    region = body.get("forecast_region", body.get("region"))
    return Forecast(body["positions"], body["velocities"], body["embedding_version"], version, region)


def _rows(a) -> list:
    return np.asarray(a, dtype=float).tolist()


def _support(user_id: str, state, robot, human, next_human, episode=None) -> bytes:
    """The binary /adapt body (docs/OPERATIONS.md, "Binary support"): a header, float32 rows, int32 episode ids."""
    groups = [np.atleast_2d(np.asarray(a, "<f4")) for a in (state, robot, human, next_human)]
    n = len(groups[0])
    if any(len(g) != n for g in groups) or groups[2].shape[1] != groups[3].shape[1]:
        raise ValueError("state, robot, human and next_human need a row each per sample; next_human as wide as human")
    uid = user_id.encode()
    widths = [g.shape[1] for g in groups[:3]]
    body = SUPPORT_HEADER.pack(b"FAS1", n, *widths, 0 if episode is None else 1, len(uid)) + uid
    body += np.concatenate(groups, 1).tobytes()
    if episode is not None:
        ids = np.asarray(episode, np.int64)
        if ids.shape != (n,) or np.abs(ids).max(initial=0) > 2**24:
            raise ValueError(f"episode: one id per sample ({n}), within ±2^24")
        body += ids.astype("<i4").tobytes()
    return body


def _predict_body(user_id, state, robot, human, recent) -> dict:
    """`recent`: (state, robot, human) rows before these, oldest first (empty at an episode's start),
    for a model that reads a window: a window model, or the window model beside a one-step one."""
    body = {"user_id": user_id, "state": _rows(state), "robot": _rows(robot), "human": _rows(human)}
    if recent is not None:
        body["recent"] = dict(zip(("state", "robot", "human"), (_rows(r) for r in recent), strict=True))
    return body


def _answer(r: httpx.Response):
    if r.status_code >= 400:
        try:
            body = r.json()
        except ValueError:
            body = {"message": r.text[:200]}
        raise error_for(r.status_code, body, r.headers.get("retry-after"))
    return r.json() if r.content else None


def _region(r: dict | None) -> Region | None:
    return None if r is None else Region(r["level"], r["radius"])


def _prediction(body: dict) -> Prediction:
    region = _region(body.get("region"))
    return Prediction(body["next_human"], body["embedding_version"], body["model_version"], region=region)


@dataclass(frozen=True)
class Call:
    """One request: what it sends, whether it is safe to repeat, and how its answer reads."""

    method: str
    path: str
    kw: dict
    retry: bool
    read: Callable = lambda body: body


def _user(user_id: str, suffix: str = "") -> str:
    return f"/users/{quote(user_id, safe='')}{suffix}"


class _API:
    """Every call of the API, defined once: `Client` and `AsyncClient` are both made from these
    (`_made_from_api`), so they cannot drift apart."""

    def __init__(self, timeouts: Timeouts):
        self.t = timeouts

    def _timeout(self, seconds):
        return httpx.Timeout(seconds, connect=self.t.connect)

    def _get(self, path, params=None) -> Call:
        return Call("GET", path, {"params": params, "timeout": self._timeout(self.t.read)}, True)

    def _write(self, method, path, body=None) -> Call:
        kw = {"timeout": self._timeout(self.t.adapt)} | ({"json": body} if body is not None else {})
        return Call(method, path, kw, False)

    def adapt(self, user_id, state, robot, human, next_human, idempotency_key: str | None = None, episode=None):
        """Register a person from a support batch; returns the stored embedding. `episode`: an id per
        row (rows in time order), where a window model's windows restart; beside a one-step model
        it also gets the person the window model's embedding (docs/OPERATIONS.md, "Which model answers")."""
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex, "Content-Type": SUPPORT_MEDIA}
        body = _support(user_id, state, robot, human, next_human, episode)
        return Call(
            "POST", "/adapt", {"content": body, "headers": headers, "timeout": self._timeout(self.t.adapt)}, True
        )

    def predict(self, user_id, state, robot, human, recent=None):
        """The next position for one row, as a Prediction."""
        body = _predict_body(user_id, state, robot, human, recent)
        return Call("POST", "/predict", {"json": body, "timeout": self._timeout(self.t.predict)}, True, _prediction)

    def predict_batch(self, user_id, state, robot, human, recent=None):
        """The next positions for rows in order, as one Prediction."""
        body = _predict_body(user_id, state, robot, human, recent)
        kw = {"json": body, "timeout": self._timeout(self.t.predict)}
        return Call("POST", "/predict/batch", kw, True, _prediction)

    def predict_horizon(self, user_id, state, robot, human, plan: Plan | None = None, plans=None, recent=None):
        """The hand over the next T steps under `plan`, or under each of `plans`, as a Forecast."""
        body = _predict_body(user_id, state, robot, human, recent) | _plans_body(plan, plans)
        kw = {"json": body, "timeout": self._timeout(self.t.predict)}
        return Call("POST", "/predict/horizon", kw, True, _forecast)

    def users(self, offset=0, limit=50):
        return self._get("/users", {"offset": offset, "limit": limit})

    def user(self, user_id):
        return self._get(_user(user_id))

    def versions(self, user_id, offset=0, limit=100):
        return self._get(_user(user_id, "/embeddings"), {"offset": offset, "limit": limit})

    def delete(self, user_id):
        return self._write("DELETE", _user(user_id))

    def readapt(self, user_id, source="stored"):
        """A new version of the person: from their stored support (`stored`), or from the rows this
        server's streams buffered for them (`live`), of keys allowed to supply them."""
        return self._write("POST", _user(user_id, "/readapt"), None if source == "stored" else {"source": source})

    def quality(self, user_id):
        """The person's live error on this server's streams, beside their support MSE, and drift."""
        return self._get(_user(user_id, "/quality"))

    def qualities(self, offset=0, limit=50):
        """A page of everyone this server has scored: those in drift first."""
        return self._get("/dashboard/quality", {"offset": offset, "limit": limit})

    def model(self):
        return self._get("/model")

    def audit(self, offset=0, limit=50):
        return self._get("/audit", {"offset": offset, "limit": limit})


# Every public method of _API, in the order it defines them.
CALLS = tuple(name for name in vars(_API) if not name.startswith("_"))


def _made_from_api(cls):
    """Give a client class one method per call of _API, sync or async as its `_send` is."""
    for name in CALLS:
        spec = getattr(_API, name)

        async def awaited(self, *args, _spec=spec, **kwargs):
            call = _spec(self._api, *args, **kwargs)
            return call.read(await self._send(call))

        def blocking(self, *args, _spec=spec, **kwargs):
            call = _spec(self._api, *args, **kwargs)
            return call.read(self._send(call))

        method = awaited if inspect.iscoroutinefunction(cls._send) else blocking
        setattr(cls, name, functools.wraps(spec)(method))
    return cls


class _Connection:
    """What both clients hold: the server, the key, the retry policy and one httpx pool."""

    _http_class: Any

    def __init__(
        self, base_url: str, key: str, timeouts: Timeouts = Timeouts(), retries: int = 3, backoff_s: float = 0.05
    ):
        self.base_url, self.key, self.retries, self.backoff_s = base_url.rstrip("/"), key, retries, backoff_s
        self.timeouts, self._api = timeouts, _API(timeouts)
        self._http = self._http_class(base_url=self.base_url, headers={"Authorization": f"Bearer {key}"})


@_made_from_api
class Client(_Connection):
    """The API's calls (see CALLS; each one's documentation is on _API) and `stream`."""

    _http_class = httpx.Client

    def _send(self, call: Call):
        for attempt in range(self.retries + 1 if call.retry else 1):
            try:
                r = self._http.request(call.method, call.path, **call.kw)
                if not (call.retry and r.status_code in RETRY_STATUS and attempt < self.retries):
                    return _answer(r)
            except httpx.TransportError:
                if not call.retry or attempt == self.retries:
                    raise
            time.sleep(self.backoff_s * 2**attempt)

    def stream(self, user_id: str, binary: bool = True) -> "Stream":
        return Stream(self, user_id, binary)

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _ws_url(base_url: str, user_id: str) -> str:
    return base_url.replace("http", "ws", 1) + f"/predict/stream?user_id={quote(user_id, safe='')}"


def _refusal(e):
    """A refused WebSocket handshake as the API's typed error."""
    response = getattr(e, "response", None)
    if response is None:
        return e
    try:
        body = json.loads(response.body or b"{}")
    except ValueError:
        body = {}
    return error_for(response.status_code, body)


class _StreamCodec:
    def __init__(self, binary: bool):
        self.binary = binary

    def encode(self, state, robot, human, plans: dict | None = None):
        """A row as a binary frame or a text one; a forecast's row (`plans`) always as text."""
        if self.binary and plans is None:
            return np.concatenate([np.asarray(v, "<f4").ravel() for v in (state, robot, human)]).tobytes()
        return json.dumps({"state": _rows(state), "robot": _rows(robot), "human": _rows(human), **(plans or {})})

    def decode_with_forecast(self, message) -> tuple[Prediction, Forecast | None]:
        if isinstance(message, bytes):
            seq, version, flags, model = ANSWER_HEADER.unpack_from(message)
            values = np.frombuffer(message, "<f4", offset=ANSWER_HEADER.size).tolist()
            region = None
            if flags & REGION:  # the region's radius and level follow the position
                values, region = values[:-2], Region(level=values[-1], radius=values[-2])
            return Prediction(values, version, model.hex(), bool(flags & 1), seq, region), None
        body = json.loads(message)
        if "error" in body:
            raise error_for(STREAM_ERROR_STATUS.get(body["error"], 422), body)
        p = Prediction(
            body["next_human"],
            body["embedding_version"],
            body["model_version"],
            body["switched"],
            body["seq"],
            _region(body.get("region")),
        )
        return p, _forecast(body) if "positions" in body else None


class Stream:
    """One person's WebSocket: `predict(state, robot, human)` sends a row and waits for its answer."""

    def __init__(self, client: Client, user_id: str, binary: bool):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        self.codec, self.timeout = _StreamCodec(binary), client.timeouts.predict
        try:
            self.ws = connect(
                _ws_url(client.base_url, user_id),
                additional_headers={"Authorization": f"Bearer {client.key}"},
                open_timeout=client.timeouts.connect,
                compression=None,  # rows are small; deflate would only add latency
            ).__enter__()
        except InvalidStatus as e:
            raise _refusal(e) from None

    def predict(self, state, robot, human) -> Prediction:
        return self._exchange(self.codec.encode(state, robot, human))[0]

    def forecast(self, state, robot, human, plan: Plan | None = None, plans=None) -> tuple[Prediction, Forecast]:
        """Send a row with a plan (or plans): its next position and the forecast under the plan,
        the rows sent before on this stream being the forecast's recent ones."""
        return _with_forecast(self._exchange(self.codec.encode(state, robot, human, _plans_body(plan, plans))))

    def _exchange(self, message) -> tuple[Prediction, Forecast | None]:
        from websockets.exceptions import ConnectionClosed

        try:
            self.ws.send(message)
            return self.codec.decode_with_forecast(self.ws.recv(self.timeout))
        except TimeoutError:  # no answer within Timeouts.predict: a later one would answer the next row
            self.ws.close()
            raise
        except ConnectionClosed as e:
            raise StreamClosed(e.rcvd.code if e.rcvd else 1006, e.rcvd.reason if e.rcvd else "") from None

    def close(self) -> None:
        self.ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@_made_from_api
class AsyncClient(_Connection):
    """The same calls as Client, awaited."""

    _http_class = httpx.AsyncClient

    async def _send(self, call: Call):
        for attempt in range(self.retries + 1 if call.retry else 1):
            try:
                r = await self._http.request(call.method, call.path, **call.kw)
                if not (call.retry and r.status_code in RETRY_STATUS and attempt < self.retries):
                    return _answer(r)
            except httpx.TransportError:
                if not call.retry or attempt == self.retries:
                    raise
            await asyncio.sleep(self.backoff_s * 2**attempt)

    async def stream(self, user_id: str, binary: bool = True) -> "AsyncStream":
        s = AsyncStream(self, user_id, binary)
        await s.open()
        return s

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()


class AsyncStream:
    def __init__(self, client: AsyncClient, user_id: str, binary: bool):
        self.client, self.user_id, self.codec = client, user_id, _StreamCodec(binary)

    async def open(self) -> None:
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        try:
            self.ws = await connect(
                _ws_url(self.client.base_url, self.user_id),
                additional_headers={"Authorization": f"Bearer {self.client.key}"},
                open_timeout=self.client.timeouts.connect,
                compression=None,
            )
        except InvalidStatus as e:
            raise _refusal(e) from None

    async def predict(self, state, robot, human) -> Prediction:
        return (await self._exchange(self.codec.encode(state, robot, human)))[0]

    async def forecast(self, state, robot, human, plan: Plan | None = None, plans=None) -> tuple[Prediction, Forecast]:
        """Stream.forecast, awaited."""
        return _with_forecast(await self._exchange(self.codec.encode(state, robot, human, _plans_body(plan, plans))))

    async def _exchange(self, message) -> tuple[Prediction, Forecast | None]:
        from websockets.exceptions import ConnectionClosed

        try:
            await self.ws.send(message)
            return self.codec.decode_with_forecast(await self.ws.recv())
        except ConnectionClosed as e:
            raise StreamClosed(e.rcvd.code if e.rcvd else 1006, e.rcvd.reason if e.rcvd else "") from None

    async def close(self) -> None:
        await self.ws.close()


def _with_forecast(answer: tuple[Prediction, Forecast | None]) -> tuple[Prediction, Forecast]:
    """A message with plans is answered with its forecast: one without is the protocol broken."""
    prediction, forecast = answer
    if forecast is None:
        raise StreamClosed(1002, "the service answered a message with plans without a forecast")
    return prediction, forecast
