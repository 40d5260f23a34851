"""The machine-readable description of /predict/stream (AsyncAPI 3.0), from the same constants and
model widths the route uses. `fastadapt asyncapi` writes asyncapi.json; a test keeps it current."""

from service.http.inputs import InputContract, inlined_schema
from service.http.routes import stream
from service.http.schemas import ForecastRegion, Region, StreamRow


def asyncapi(contract: InputContract) -> dict:
    dims, width, dh = contract.dims, sum(contract.dims.values()), contract.dims["human"]
    region, forecast_region = inlined_schema(Region), inlined_schema(ForecastRegion)
    forecast_region["properties"]["radius"]["maxItems"] = contract.max_horizon
    trajectory = {"type": "array", "description": "T rows for `plan`, K lists of T rows for `plans`"}
    messages = {
        "rowJson": {
            "contentType": "application/json",
            "summary": "one input row, as a text frame; with `plan` or `plans` also a forecast over the plan's "
            "steps, the rows sent before it on this connection being its `recent`",
            "payload": contract.limit(inlined_schema(StreamRow), "row"),
        },
        "rowBinary": {
            "contentType": "application/octet-stream",
            "summary": f"one input row, as a binary frame: {width} little-endian float32 "
            f"(state {dims['state']}, robot {dims['robot']}, human {dims['human']}), {4 * width} bytes",
            "payload": {"type": "string", "format": "binary", "minLength": 4 * width, "maxLength": 4 * width},
        },
        "answerJson": {
            "contentType": "application/json",
            "summary": "the answer to a text frame",
            "payload": {
                "type": "object",
                "required": ["seq", "next_human", "embedding_version", "model_version", "switched", "region"],
                "properties": {
                    "seq": {"type": "integer", "minimum": 0, "description": "the message's number on this stream"},
                    "next_human": {"type": "array", "items": {"type": "number"}, "minItems": dh, "maxItems": dh},
                    "embedding_version": {"type": "integer"},
                    "model_version": {"type": "string"},
                    "switched": {"type": "boolean", "description": "true on the first answer after a re-registration"},
                    "region": {
                        "description": "how sure next_human is: the next position lies within `radius` (raw units) of "
                        "it with probability `level`, kept calibrated on this connection's own rows; null where the "
                        "answering model has no calibration (GET /model `calibration`)",
                        "oneOf": [region, {"type": "null"}],
                    },
                    "positions": {**trajectory, "description": "a forecast message's hand at t+1 … t+T"},
                    "velocities": {**trajectory, "description": "its velocity over each step"},
                    "forecast_model_version": {"type": "string", "description": "the model that forecast"},
                    "forecast_region": {
                        "description": "a forecast message's region at each step: the hand at step k lies within "
                        "`radius[k]` (raw units) of positions[k] with probability `level`, under every plan; null "
                        "where the model that forecast has no calibration (a one-step model rolled out)",
                        "oneOf": [forecast_region, {"type": "null"}],
                    },
                },
            },
        },
        "answerBinary": {
            "contentType": "application/octet-stream",
            "summary": f"the answer to a binary frame, {stream.ANSWER_HEADER.size + 4 * dh} bytes, or "
            f"{stream.ANSWER_HEADER.size + 4 * dh + stream.REGION_TAIL.size} with a region, little-endian: "
            "uint32 seq, uint32 embedding_version, uint8 flags (bit 0: switched; bit 1: a region follows), 3 bytes "
            f"padding, the model version as 8 raw bytes (its 16 hex digits), then next_human as {dh} float32, then "
            "with bit 1 the region: float32 radius (raw units), float32 level",
            "payload": {"type": "string", "format": "binary"},
        },
        "error": {
            "contentType": "application/json",
            "summary": "a bad frame's answer (text, whichever the frame was), a forecast this server cannot "
            "make (no_forecasts), or a forecast message over 64 KiB while the adapt processes that parse it are "
            "restarting or full (restarting, busy: send it again shortly); the stream stays open",
            "payload": {
                "type": "object",
                "required": ["seq", "error", "message"],
                "properties": {
                    "seq": {"type": "integer"},
                    "error": {"enum": ["bad_input", "no_forecasts", "restarting", "busy"]},
                    "field": {"type": "string"},
                    "message": {"type": "string"},
                },
            },
        },
    }
    closes = {
        str(stream.CLOSE_DELETED): "the person was deleted",
        str(stream.CLOSE_STALE): "the person's newest embedding is of another model",
        str(stream.CLOSE_NOT_READING): "answers stopped draining for stream_send_timeout_s: the client is not reading",
        str(stream.CLOSE_REVOKED): "the stream's key was revoked (within the change feed's bound plus 0.1 s)",
        "1009": "a message over the protocol limit (1 MiB)",
        "1001": "the server is shutting down",
    }
    return {
        "asyncapi": "3.0.0",
        "info": {
            "title": "fastadapt /predict/stream",
            "version": "1",
            "description": "One person per connection (?user_id=ID), one input row per message, one answer per "
            "message, in order. The upgrade request carries Authorization: Bearer KEY (role robot or operator); "
            "a refused upgrade answers with the HTTP API's status and JSON error (401, 403 a role or a browser "
            "Origin not allowed, 404 unknown user, 409 stale embedding, 421 on a control-plane process, 422 bad "
            "user id, 429 the key holds FASTADAPT_STREAMS_PER_KEY open streams already). "
            "Each connection is answered one message per turn of the server's loop and at most "
            "FASTADAPT_STREAM_MAX_RATE_HZ messages a second; faster frames wait. With a model that reads a "
            "window (GET /model: window H > 1, or a window_model beside a one-step model, which answers "
            "the stream of a person registered with episodes) a connection's rows are consecutive steps of one "
            "episode: each answer reads the last H rows sent on it (at first fewer: the window repeats the first "
            "row), so a new episode takes a new connection; each answer names the model that gave it. "
            f"Text messages over {stream.max_message_bytes(contract)} bytes "
            "are answered with an error. A text message with `plan` or `plans` (at most FASTADAPT_MAX_PLANS plans of "
            "FASTADAPT_MAX_HORIZON steps) is also answered with the forecast of POST /predict/horizon; binary frames "
            "carry rows only. Close codes: " + "; ".join(f"{k}: {v}" for k, v in closes.items()) + ".",
        },
        "channels": {
            "stream": {
                "address": "/predict/stream?user_id={user_id}",
                "parameters": {"user_id": {"description": "1 to 128 of A-Z a-z 0-9 _ . @ -"}},
                "messages": {k: {"$ref": f"#/components/messages/{k}"} for k in messages},
            }
        },
        "operations": {
            "sendRow": {
                "action": "receive",
                "channel": {"$ref": "#/channels/stream"},
                "messages": [
                    {"$ref": "#/channels/stream/messages/rowJson"},
                    {"$ref": "#/channels/stream/messages/rowBinary"},
                ],
            },
            "answer": {
                "action": "send",
                "channel": {"$ref": "#/channels/stream"},
                "messages": [
                    {"$ref": f"#/channels/stream/messages/{k}"} for k in ("answerJson", "answerBinary", "error")
                ],
            },
        },
        "components": {"messages": messages},
        "x-close-codes": closes,
    }
