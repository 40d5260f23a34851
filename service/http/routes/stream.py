"""/predict/stream: a WebSocket for control loops. One person per connection, one input row per
message, one answer per message, in order; with a window model the connection's rows are one
episode's consecutive steps and it keeps their window. The protocol is in docs/OPERATIONS.md
("Streaming") and, machine readable, in asyncapi.json (`fastadapt asyncapi`); the constants below
are its numbers."""

import asyncio
import struct
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from models.contract import INPUTS
from service import metrics
from service.domain.access import roles_for
from service.domain.forecasting import forecast_for
from service.domain.online import ConnectionOnline, store_online
from service.errors import (
    BadInput,
    Busy,
    ForeignOrigin,
    NoForecasts,
    Restarting,
    ServiceError,
    StaleEmbedding,
    TooManyStreams,
    UnknownUser,
)
from service.http import tasks
from service.http.errors import error_response
from service.http.inputs import InputContract, stream_text
from service.http.routes.predict import INLINE_BYTES
from service.http.schemas import USER_ID_RULE, is_user_id
from service.http.services import Services, services
from service.values import Caller

router = APIRouter()
ROLES = roles_for("robot")
MAX_MESSAGE_BYTES = 64 * 1024  # larger messages get an error answer; the stream stays open
ANSWER_HEADER = struct.Struct("<IIB3x8s")  # seq, embedding version, flags (1: switched), model version
SWITCHED, REGION = 1, 2  # flags: the embedding changed; a region follows the position
REGION_TAIL = struct.Struct("<ff")  # the region: radius, level
CLOSE_DELETED, CLOSE_STALE, CLOSE_NOT_READING, CLOSE_REVOKED = 4404, 4409, 4408, 4401
WATCH_S = 0.1  # how often a stream checks that its person is still served


@router.websocket("/predict/stream")
async def predict_stream(ws: WebSocket):
    svc = services(ws)
    user_id = ws.query_params.get("user_id", "")
    held = svc.streams_by_key
    try:
        caller = svc.keys.check(ws.scope["headers"], ROLES)
        origin = ws.headers.get("origin")
        if origin is not None and origin not in svc.stream_origins:
            raise ForeignOrigin(origin)  # a browser page of another site, with a key it was given
        if not is_user_id(user_id):
            raise BadInput("user_id", f"a query parameter of {USER_ID_RULE}")
        user = svc.runtime.cached(user_id)
        limit = svc.settings.streams_per_key
        if held.get(caller.name, 0) >= limit:  # each stream has its own rate budget: bound them per key
            metrics.STREAMS_REFUSED.inc()
            raise TooManyStreams(caller.name, limit)
    except ServiceError as e:  # refused at the handshake, with the HTTP status and body of the API
        return await ws.send_denial_response(error_response(e))
    held[caller.name] = held.get(caller.name, 0) + 1
    try:
        await _serve(ws, svc, user_id, user, caller)
    finally:
        held[caller.name] -= 1
        if not held[caller.name]:
            del held[caller.name]


async def _serve(ws: WebSocket, svc: Services, user_id: str, user, caller: Caller) -> None:
    runtime, contract = svc.runtime, svc.contract
    await ws.accept()
    metrics.STREAMS_OPEN.inc()
    width = sum(contract.dims[g] for g in INPUTS)
    version_bytes = {m.version: bytes.fromhex(m.version) for m in filter(None, (runtime.model, runtime.window))}
    last_version = user.embedding_version
    state = {"sending_since": None}
    scoring = svc.quality.connection(user_id, user, caller.name)  # live quality (service/domain/quality.py)
    online = ConnectionOnline(runtime, svc.settings.online, svc.settings.online_store_s)
    watcher = asyncio.create_task(_watch(ws, svc, user_id, caller, state, asyncio.current_task(), scoring, online))
    # This connection's last rows, as many as the longest window either model reads.
    past: deque[np.ndarray] = deque(maxlen=runtime.longest_window)
    seq = -1
    largest = max_message_bytes(contract)
    pace = Pacer(svc.settings.stream_max_rate_hz, svc.settings.stream_max_bytes_per_s, largest)
    store = _Storing(svc, user_id, caller, online)
    try:
        while True:
            await pace()
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            await pace.charge(len(message.get("bytes") or message.get("text") or ""))
            seq += 1
            binary = message.get("bytes") is not None
            try:
                text = message.get("text") or ""
                if not binary and INLINE_BYTES < len(text) <= largest:
                    # A forecast's message of many plans: parsed in an adapt process, as a large
                    # /predict/horizon body is (one pydantic call holds the interpreter for ms).
                    x, plans = await svc.offload.run(tasks.stream_text, text.encode())
                else:
                    x, plans = _row_of(message, binary, width, contract, largest)
                cached = user = runtime.cached(user_id)
            except (UnknownUser, StaleEmbedding) as e:
                return await _close_for(ws, e)
            except (BadInput, Restarting, Busy) as e:  # the row is answered with the error; the stream goes on
                await _send(ws, state, text=_error(seq, e))
                continue
            past.append(x)  # this connection's last steps: one episode, from the first message on
            forecast = None
            if plans is not None:  # a forecast message: the rows before this one are its `recent`
                try:
                    before = np.stack(list(past)[:-1]) if len(past) > 1 else None
                    # In its own process, as /predict/horizon's: the other streams' rows need the loop.
                    forecast = await forecast_for(runtime, svc.rollouts, cached, True, x, before, *plans)
                except (NoForecasts, BadInput, Restarting, Busy) as e:  # the row stays in the window: a good row
                    await _send(ws, state, text=_error(seq, e))
                    continue
            user, nxt, region, a = online.predict(user, past)
            switched = user.embedding_version != last_version
            last_version = user.embedding_version
            if binary:
                flags = (SWITCHED if switched else 0) | (REGION if region is not None else 0)
                head = ANSWER_HEADER.pack(seq, user.embedding_version, flags, version_bytes[user.model_version])
                tail = REGION_TAIL.pack(region["radius"], region["level"]) if region is not None else b""
                await _send(ws, state, data=head + nxt.astype("<f4").tobytes() + tail)
            else:
                answer = {
                    "seq": seq,
                    "next_human": nxt,
                    "embedding_version": user.embedding_version,
                    "model_version": user.model_version,
                    "switched": switched,
                    "region": region,
                }
                if forecast is not None:
                    rolled, _, answer["forecast_model_version"] = forecast
                    answer["forecast_region"] = rolled.region
                text = orjson.dumps(answer, option=orjson.OPT_SERIALIZE_NUMPY)
                if forecast is not None:  # its K × T rows were written as JSON where they were rolled out
                    text = text[:-1] + b"," + rolled.json_members + b"}"
                await _send(ws, state, text=text)
            scoring.add(x, a, nxt, user)  # after the answer is out: its bookkeeping never delays it
            if online.due():
                store.now()
    except WebSocketDisconnect:
        return
    except RuntimeError:
        if ws.application_state != WebSocketState.DISCONNECTED:
            raise
        return  # the watcher closed the stream (the person was deleted) while an answer was going out
    except asyncio.CancelledError:
        if not state.get("dropped"):
            raise  # the server is shutting down
        metrics.STREAMS_DROPPED.inc()
        try:  # the buffer is full, so even the close frame may not get out
            await asyncio.wait_for(ws.close(CLOSE_NOT_READING, "answers are not being read"), 1)
        except (TimeoutError, RuntimeError):
            pass
    finally:
        watcher.cancel()
        scoring.flush()
        scoring.region(online.take_region())
        store.now()
        metrics.STREAMS_OPEN.dec()


class _Storing:
    """Stores a connection's online state as a new version off the event loop (service/domain/online.py),
    where the key may supply the person and this process writes; one store at a time, and the last
    one, at close, still runs after the connection is gone (the server waits for its thread)."""

    def __init__(self, svc: Services, user_id: str, caller: Caller, online: ConnectionOnline):
        self.svc, self.user_id, self.caller, self.online = svc, user_id, caller, online
        self.allowed = svc.settings.plane != "predict"
        self.running: asyncio.Future | None = None

    def now(self) -> None:
        if not self.allowed or (self.running is not None and not self.running.done()):
            return
        taken = self.online.snapshot()
        if taken is None or not self.svc.keys.may_supply(self.caller.name, self.user_id):
            return  # nothing new, or what it learned serves this connection alone
        self.running = asyncio.get_running_loop().run_in_executor(None, self._store, *taken)

    def _store(self, base, state, rows) -> None:
        svc, s = self.svc, self.svc.settings
        row = store_online(
            svc.write_sessions, self.user_id, base, state, rows, self.caller, s.keep_versions, s.online_store_s
        )
        if row is not None:
            self.online.own_version = row.version
            svc.runtime.remember(row)


class Pacer:
    """Each connection's turn: one message per turn of the event loop, so frames that arrived
    together are not answered back to back while other clients wait, and at most `rate` messages
    a second (a token bucket holding 10 ms of them, so a control loop's jitter never waits) and
    `bytes_per_s` bytes (`charge`: a bucket that holds the largest message). A client that sends
    faster waits; meanwhile its frames queue and the server stops reading its socket, so its
    backlog stays in its own buffers."""

    def __init__(self, rate: float, bytes_per_s: float = float("inf"), largest: int = 0):
        self.rate, self.capacity = rate, max(1.0, rate / 100)
        self.tokens, self.last = self.capacity, time.monotonic()
        # Bytes too: a bucket that holds the largest message, refilled at `bytes_per_s`.
        self.bytes_per_s, self.byte_capacity = bytes_per_s, max(largest, bytes_per_s / 100)
        self.byte_tokens, self.byte_last = self.byte_capacity, self.last

    async def charge(self, n: int) -> None:
        """A message of n bytes was read: past the byte rate, it waits its turn."""
        now = time.monotonic()
        self.byte_tokens = min(self.byte_capacity, self.byte_tokens + (now - self.byte_last) * self.bytes_per_s) - n
        self.byte_last = now
        if self.byte_tokens < 0:
            await asyncio.sleep(-self.byte_tokens / self.bytes_per_s)

    async def __call__(self) -> None:
        await asyncio.sleep(0)
        while True:
            now = time.monotonic()
            self.tokens = min(self.capacity, self.tokens + (now - self.last) * self.rate)
            self.last = now
            if self.tokens >= 1:
                self.tokens -= 1
                return
            # The event loop's timers tick in milliseconds: a shorter sleep would not wait at all.
            await asyncio.sleep(max((1 - self.tokens) / self.rate, 0.001))


def _row_of(message: Mapping[str, Any], binary: bool, width: int, contract: InputContract, largest: int):
    """The message's checked row, and its plans (contract.plans) where a text message asks a forecast."""
    if binary:
        data = message["bytes"]
        if len(data) != 4 * width:
            why = f"a binary frame is {width} little-endian float32 (state, robot, human): {4 * width} bytes"
            raise BadInput("frame", f"{why}, got {len(data)}")
        x = np.frombuffer(data, "<f4").astype(np.float32)
        if not (np.abs(x) <= contract.joined_bound).all():  # NaN and inf fail this too
            raise BadInput("frame", "holds NaN, infinity or a value outside the model's range (GET /model)")
        return x, None
    text = message.get("text") or ""
    if len(text) > largest:
        raise BadInput("frame", f"over {largest} bytes")
    return stream_text(contract, text.encode())


def max_message_bytes(contract) -> int:
    """A text message's limit: a row's, and room for the most plans of the most steps (a number
    written in under 32 bytes)."""
    return MAX_MESSAGE_BYTES + 32 * contract.max_plans * contract.max_horizon * contract.dims["human"]


def _error(seq: int, e: ServiceError) -> bytes:
    return orjson.dumps({"seq": seq, "error": e.code, **e.detail, "message": e.message})


async def _close_for(ws: WebSocket, e: UnknownUser | StaleEmbedding) -> None:
    """The person was deleted, or moved to another model than this server's."""
    await ws.close(CLOSE_DELETED if isinstance(e, UnknownUser) else CLOSE_STALE, e.message[:120])


async def _send(ws: WebSocket, state: dict, text: bytes | None = None, data: bytes | None = None) -> None:
    state["sending_since"] = asyncio.get_running_loop().time()
    if data is not None:
        await ws.send_bytes(data)
    else:
        await ws.send_text(text.decode() if text is not None else "")
    state["sending_since"] = None


async def _watch(ws: WebSocket, svc: Services, user_id: str, caller: Caller, state, main, scoring, online) -> None:
    """Close the stream when its person is deleted (or moves to another model) or its key is
    revoked, even while the client sends nothing, drop a client whose answers have stopped
    draining, and score the rows held (a slow control loop's rows are scored within WATCH_S, not
    only every batch)."""
    loop, runtime, send_timeout = asyncio.get_running_loop(), svc.runtime, svc.settings.stream_send_timeout_s
    while True:
        await asyncio.sleep(WATCH_S)
        scoring.flush()
        scoring.region(online.take_region())
        since = state["sending_since"]
        if since is not None and loop.time() - since > send_timeout:
            state["dropped"] = True  # the send is stuck behind a full buffer: the client stopped reading
            main.cancel()
            return
        if not svc.keys.active(caller.name):  # revoked: the key ring reloaded without it (the change feed)
            await ws.close(CLOSE_REVOKED, f"key {caller.name[:64]!r} was revoked")
            return
        try:
            runtime.cached(user_id)
        except (UnknownUser, StaleEmbedding) as e:
            return await _close_for(ws, e)
