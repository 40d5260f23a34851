"""The binary form of an /adapt body: float32 arrays behind a small header, so a support set of
1,000 rows is 72 KB to copy instead of ~400 KB of JSON numbers to parse. Media type
`application/vnd.fastadapt.support`; all numbers little-endian:

| bytes | field |
|---|---|
| 4 | magic `FAS1` |
| 4 | uint32 rows n |
| 2, 2, 2 | uint16 widths of state, robot and human (the model's, as GET /model gives them) |
| 1 | uint8 flags: 1 = episode ids follow the rows |
| 1 | uint8 length L of the user id (1 to 128) |
| L | the user id, ASCII, as in JSON bodies |
| n · (state + robot + 2 · human) · 4 | float32 rows, each [state, robot, human, next_human] |
| n · 4 | int32 episode ids, only with flag 1 |

The same checks as the JSON form follow (row counts, ranges, ids); a body of any other length is
refused."""

import struct

import numpy as np

from models.contract import GROUPS, width_of
from service.errors import BadInput
from service.http.schemas import USER_ID_RULE, is_user_id

MEDIA_TYPE = "application/vnd.fastadapt.support"
MAGIC = b"FAS1"
HEADER = struct.Struct("<4sIHHHBB")
EPISODES = 1
EPISODE_BOUND = 2**24  # as schemas.EpisodeId


def user_id_of(raw: bytes) -> str:
    """The id a binary body names, or "" where it names none that is valid (for the audit of a
    body refused for anything else)."""
    if len(raw) < HEADER.size or raw[:4] != MAGIC:
        return ""
    id_len = raw[HEADER.size - 1]
    try:
        user_id = raw[HEADER.size : HEADER.size + id_len].decode("ascii")
    except UnicodeDecodeError:
        return ""
    return user_id if len(user_id) == id_len and is_user_id(user_id) else ""


def decode_support(raw: bytes, dims: dict[str, int], max_rows: int) -> tuple[str, dict[str, np.ndarray]]:
    """(user id, {state, robot, human, next_human[, episode]}) of a binary body, unchecked in range
    and in its count of rows but for the bound `max_rows` (checked before the body's size)."""
    if len(raw) < HEADER.size:
        raise BadInput("body", f"a binary support starts with a {HEADER.size}-byte header, got {len(raw)} bytes")
    magic, n, ds, dr, dh, flags, id_len = HEADER.unpack_from(raw)
    if magic != MAGIC:
        raise BadInput("body", f"a binary support starts with {MAGIC!r}")
    if (ds, dr, dh) != (dims["state"], dims["robot"], dims["human"]):
        raise BadInput(
            "body", f"widths {[ds, dr, dh]}; this model takes {[dims[g] for g in ('state', 'robot', 'human')]}"
        )
    if flags & ~EPISODES:
        raise BadInput("body", f"unknown flags {flags:#x}")
    user_id = user_id_of(raw)
    if not user_id:
        raise BadInput("user_id", USER_ID_RULE)
    if not 0 < n <= max_rows:
        raise BadInput("support.state", f"needs 1 to {max_rows} rows, got {n}")
    widths = [width_of(g, dims) for g in GROUPS]
    start = HEADER.size + id_len
    floats = n * sum(widths)
    want = start + 4 * floats + (4 * n if flags & EPISODES else 0)
    if len(raw) != want:
        raise BadInput("body", f"{n} rows with these widths make a body of {want} bytes, got {len(raw)}")
    rows = np.frombuffer(raw, "<f4", floats, start).reshape(n, sum(widths))
    edges = np.cumsum([0, *widths])
    support: dict[str, np.ndarray] = {
        g: rows[:, edges[i] : edges[i + 1]].astype(np.float32) for i, g in enumerate(GROUPS)
    }
    if flags & EPISODES:
        episode = np.frombuffer(raw, "<i4", n, start + 4 * floats).astype(np.int64)
        if not (np.abs(episode) <= EPISODE_BOUND).all():
            raise BadInput("support.episode", f"ids must lie within ±{EPISODE_BOUND}")
        support["episode"] = episode
    return user_id, support
