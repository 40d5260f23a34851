"""The Open Inference Protocol (KServe's v2 protocol, as Triton, KServe, MLServer and Seldon speak it):
its request read into named arrays and its answer written, with the binary tensor extension.

A request is a JSON header, optionally followed by the raw bytes of the tensors whose parameters
give a `binary_data_size`; the header's length is then in the Inference-Header-Content-Length
header. An answer is written the same way where the caller asks for binary outputs (an output's
`binary_data`, or the request's `binary_data_output`). What each model takes and gives is in
routes/oip.py; docs/OPERATIONS.md ("The Open Inference Protocol") documents both.
"""

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import orjson
from fastapi import Response
from pydantic import Field, StrictBool, StrictFloat, StrictInt, StrictStr

from service.errors import BadInput, UnsupportedMediaType
from service.http.inputs import parse_json
from service.http.schemas import USER_ID_RULE, Body, Num, Rows, is_user_id

HEADER_LENGTH = "inference-header-content-length"
# tritonclient sends binary bodies with no content type; a JSON header may say it is JSON.
MEDIA = ("", "application/json", "application/octet-stream")
DATATYPES: dict[str, np.dtype] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}

Param = StrictBool | StrictInt | StrictFloat | Annotated[StrictStr, Field(max_length=256)]
Params = Annotated[dict[Annotated[str, Field(max_length=64)], Param], Field(max_length=16)]
# The protocol's data: flat in row-major order (what tritonclient sends) or nested as the shape.
Data = Annotated[list[Num], Field(fail_fast=True)] | Rows | Annotated[list[Rows], Field(fail_fast=True)]
Dim = Annotated[int, Field(strict=True, ge=0, le=2**31)]


class TensorIn(Body):
    name: str = Field(max_length=64)
    shape: list[Dim] = Field(max_length=4)
    datatype: str = Field(max_length=16)
    parameters: Params | None = None
    data: Data | None = None


class TensorOut(Body):
    name: str = Field(max_length=64)
    parameters: Params | None = None


class InferRequest(Body):
    id: str | None = Field(None, max_length=256)
    parameters: Params | None = None
    inputs: list[TensorIn] = Field(min_length=1, max_length=8)
    outputs: list[TensorOut] | None = Field(None, max_length=8)

    def strings_written(self) -> int:
        """The keys and string values of this request with each key once (inputs.parse_json)."""
        n = len(self.model_fields_set) + (self.id is not None) + _param_strings(self.parameters)
        for t in self.inputs:  # name and datatype are strings: 2 values
            n += len(t.model_fields_set) + 2 + _param_strings(t.parameters)
        for o in self.outputs or ():
            n += len(o.model_fields_set) + 1 + _param_strings(o.parameters)
        return n


def _param_strings(params: dict | None) -> int:
    return 0 if params is None else len(params) + sum(isinstance(v, str) for v in params.values())


@dataclass(frozen=True)
class Inference:
    """A parsed request: the person, the arrays by name (as sent: float32 or float64) and which
    outputs to write, each with whether in binary."""

    id: str | None
    user_id: str
    tensors: dict[str, np.ndarray]
    outputs: dict[str, bool] | None  # None: every output, binary as `binary_all` says
    binary_all: bool


@dataclass(frozen=True)
class _Layout:
    """A header whose tensors are all binary, read once: where each tensor lies in the bytes after it."""

    inference: Inference  # its tensors empty
    tensors: tuple[tuple[str, np.dtype, int, int, tuple[int, ...]], ...]  # name, dtype, count, offset, shape
    size: int  # the bytes after the header


# A control loop sends the same header every tick (its person, shapes and sizes), and only the
# bytes after it change: a header read before is not parsed and validated again. Bounded: emptied
# when full.
_LAYOUTS: dict[bytes, _Layout] = {}
LAYOUTS_KEPT = 256


def parse(raw: bytes, content_type: str, header_length: str | None) -> Inference:
    """A request's body as an Inference, or a BadInput naming what is wrong."""
    if content_type.split(";", 1)[0].strip().lower() not in MEDIA:
        raise UnsupportedMediaType(content_type)
    head, blobs = _split(raw, header_length)
    known = _LAYOUTS.get(head)
    if known is not None and known.size == len(blobs):
        tensors = {n: np.frombuffer(blobs, t, c, o).reshape(s) for n, t, c, o, s in known.tensors}
        i = known.inference
        return Inference(i.id, i.user_id, tensors, i.outputs, i.binary_all)
    inference, layout = _parse(head, blobs)
    if layout is not None:
        if len(_LAYOUTS) >= LAYOUTS_KEPT:
            _LAYOUTS.clear()
        _LAYOUTS[head] = layout
    return inference


def _parse(head: bytes, blobs: bytes) -> tuple[Inference, _Layout | None]:
    """The request, and its layout where every tensor came as bytes (None otherwise)."""
    request = parse_json("application/json", head, InferRequest)
    params = request.parameters or {}
    user_id = params.get("user_id")
    if not isinstance(user_id, str) or not is_user_id(user_id):
        raise BadInput("parameters.user_id", f"the person: a request parameter of {USER_ID_RULE}")
    tensors: dict[str, np.ndarray] = {}
    where: list | None = []
    offset = 0
    for i, t in enumerate(request.inputs):
        if t.name in tensors:
            raise BadInput(f"inputs[{i}].name", f"{t.name!r} is sent twice")
        a, after = _tensor(t, f"inputs[{i}]", blobs, offset)
        tensors[t.name] = a
        if t.data is None and where is not None:
            where.append((t.name, a.dtype, a.size, offset, a.shape))
        else:
            where = None
        offset = after
    if offset != len(blobs):
        raise BadInput("body", f"{len(blobs) - offset} bytes after the tensors' binary_data_size")
    outputs = None
    if request.outputs is not None:
        outputs = {o.name: (o.parameters or {}).get("binary_data") is True for o in request.outputs}
    binary_all = params.get("binary_data_output") is True
    inference = Inference(request.id, user_id, tensors, outputs, binary_all)
    if where is None:
        return inference, None
    return inference, _Layout(Inference(request.id, user_id, {}, outputs, binary_all), tuple(where), len(blobs))


def _split(raw: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    if header_length is None:
        return raw, b""
    if not header_length.isdigit() or not 0 < int(header_length) <= len(raw):
        raise BadInput("Inference-Header-Content-Length", f"the JSON header's length: 1 to {len(raw)} bytes")
    n = int(header_length)
    return raw[:n], raw[n:]


def _tensor(t: TensorIn, where: str, blobs: bytes, offset: int) -> tuple[np.ndarray, int]:
    dtype = DATATYPES.get(t.datatype)
    if dtype is None:
        raise BadInput(f"{where}.datatype", f"{t.datatype!r}: this model takes {' or '.join(DATATYPES)}")
    count = math.prod(t.shape)
    size = (t.parameters or {}).get("binary_data_size")
    if size is not None:
        if t.data is not None or type(size) is not int:
            raise BadInput(f"{where}.parameters.binary_data_size", "a byte count, for a tensor sent without `data`")
        if size != count * dtype.itemsize or offset + size > len(blobs):
            raise BadInput(
                f"{where}.parameters.binary_data_size",
                f"shape {t.shape} of {t.datatype} is {count * dtype.itemsize} bytes; {size} said, "
                f"{len(blobs) - offset} left in the body",
            )
        return np.frombuffer(blobs, dtype, count, offset).reshape(t.shape), offset + size
    if t.data is None:
        raise BadInput(f"{where}.data", "send the tensor's data, or its bytes with binary_data_size")
    try:
        a = np.asarray(t.data, np.float64)
    except ValueError:  # nested lists of unequal lengths
        raise BadInput(f"{where}.data", "nested lists must be rectangular") from None
    if a.size != count:
        raise BadInput(f"{where}.data", f"shape {t.shape} needs {count} numbers, got {a.size}")
    return a.reshape(t.shape), offset


def tensor_meta(name: str, shape: list[int]) -> dict:
    return {"name": name, "datatype": "FP32", "shape": shape}


def answer(
    inference: Inference, model_name: str, model_version: str, outputs: dict[str, np.ndarray], parameters: dict
) -> Response:
    """The protocol's answer: the outputs asked for (all where none was named), as JSON data or,
    where asked, as bytes after the JSON header."""
    wanted = inference.outputs
    if wanted is None:
        wanted = dict.fromkeys(outputs, inference.binary_all)
    unknown = [n for n in wanted if n not in outputs]
    if unknown:
        raise BadInput("outputs", f"no output {unknown[0]!r}: this model gives {', '.join(outputs)}")
    written, blobs = [], []
    for name, binary in wanted.items():
        a = np.ascontiguousarray(outputs[name], "<f4")
        tensor = tensor_meta(name, list(a.shape))
        if binary:
            data = a.tobytes()
            tensor["parameters"] = {"binary_data_size": len(data)}
            blobs.append(data)
        else:
            tensor["data"] = a.ravel()
        written.append(tensor)
    body = {"model_name": model_name, "model_version": model_version, "parameters": parameters, "outputs": written}
    if inference.id is not None:
        body["id"] = inference.id
    head = orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)
    if not blobs:
        return Response(head, media_type="application/json")
    headers = {"Inference-Header-Content-Length": str(len(head))}
    return Response(b"".join([head, *blobs]), media_type="application/octet-stream", headers=headers)
