"""The data contract: arrays of (x, y) timesteps with user and episode ids, in one .npz."""

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.contract import GROUPS, INPUTS, TARGET, ContractError

ARRAYS = (*GROUPS, "user", "episode")
# What the robot planned, where a dataset records it (simulated ones do, airhockey/simulate.py):
# the guidance reference (N, dh), its gains (N, 3: stiffness, damping, force limit) and the step
# of a planned segment (N,), -1 outside one. Forecasts over a horizon need them (research/horizon/).
PLAN_ARRAYS = ("reference", "guide_gains", "plan_step")


class DataError(ContractError):
    """A dataset that breaks the data contract; the message says what is wrong."""


@dataclass
class Dataset:
    state: np.ndarray
    robot: np.ndarray
    human: np.ndarray
    next_human: np.ndarray
    user: np.ndarray
    episode: np.ndarray
    meta: dict = field(default_factory=dict)
    reference: np.ndarray | None = None
    guide_gains: np.ndarray | None = None
    plan_step: np.ndarray | None = None

    def __post_init__(self):
        validate(self)

    def __len__(self) -> int:
        return len(self.user)

    @property
    def dims(self) -> dict[str, int]:
        return {"state": self.state.shape[1], "robot": self.robot.shape[1], "human": self.human.shape[1]}

    @property
    def users(self) -> np.ndarray:
        return np.unique(self.user)

    @property
    def has_plans(self) -> bool:
        return self.plan_step is not None

    def subset(self, mask: np.ndarray) -> "Dataset":
        plans = {k: getattr(self, k)[mask] for k in PLAN_ARRAYS if getattr(self, k) is not None}
        return Dataset(**{k: getattr(self, k)[mask] for k in ARRAYS}, meta=self.meta, **plans)

    def of_users(self, users) -> "Dataset":
        return self.subset(np.isin(self.user, np.asarray(list(users))))


def validate(d: Dataset) -> None:
    n = None
    for name in ARRAYS:
        a = getattr(d, name)
        if not isinstance(a, np.ndarray):
            raise DataError(f"{name}: expected a numpy array, got {type(a).__name__}")
        want_ndim = 2 if name in GROUPS else 1
        if a.ndim != want_ndim:
            raise DataError(f"{name}: expected {want_ndim} dimensions, got shape {a.shape}")
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise DataError(f"{name}: has {len(a)} rows but state has {n}")
        if name in GROUPS:
            if a.shape[1] == 0:
                raise DataError(f"{name}: has no columns")
            if not np.issubdtype(a.dtype, np.floating):
                raise DataError(f"{name}: expected floats, got {a.dtype}")
            bad = ~np.isfinite(a)
            if bad.any():
                row = int(np.argwhere(bad)[0, 0])
                raise DataError(f"{name}: {int(bad.sum())} non-finite values, first in row {row}")
        elif not np.issubdtype(a.dtype, np.integer):
            raise DataError(f"{name}: expected integer ids, got {a.dtype}")
    if n == 0:
        raise DataError("dataset has no rows")
    if d.human.shape[1] != d.next_human.shape[1]:
        raise DataError(f"human has {d.human.shape[1]} columns but next_human has {d.next_human.shape[1]}")
    present = [k for k in PLAN_ARRAYS if getattr(d, k) is not None]
    if present and len(present) != len(PLAN_ARRAYS):
        raise DataError(f"plan arrays come together: {list(PLAN_ARRAYS)}, got only {present}")
    for k, cols in zip(PLAN_ARRAYS, (d.human.shape[1], 3, None), strict=True):
        a = getattr(d, k)
        if a is None:
            continue
        if len(a) != n or (cols is not None and a.shape[1:] != (cols,)) or (cols is None and a.ndim != 1):
            raise DataError(f"{k}: shape {a.shape} does not fit {n} rows")
        if not np.all(np.isfinite(a)):
            raise DataError(f"{k}: non-finite values")


def save_npz(d: Dataset, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: getattr(d, k) for k in (*ARRAYS, *PLAN_ARRAYS) if getattr(d, k) is not None}
    np.savez(path, **arrays, meta=np.array(json.dumps(d.meta)))


def load_npz(path: str | Path) -> Dataset:
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    # Our own handle: numpy leaves its file open when a truncated archive fails to open.
    with open(path, "rb") as f:
        try:
            z = np.load(f, allow_pickle=False)
        except Exception as e:  # a truncated or foreign file
            raise DataError(f"{path}: not a readable .npz ({e})") from e
        with z:
            missing = [k for k in ARRAYS if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing arrays {missing}")
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
            plans = {k: z[k] for k in PLAN_ARRAYS if k in z.files}
            return Dataset(**{k: z[k] for k in ARRAYS}, meta=meta, **plans)


def import_csv(path: str | Path) -> Dataset:
    """Columns user, episode, state_*, robot_*, human_*, next_human_* (any number of each)."""
    import csv

    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise DataError(f"{path}: empty file") from None
        rows = list(reader)
    for col in ("user", "episode"):
        if col not in header:
            raise DataError(f"{path}: missing column '{col}'")
    groups = {g: [i for i, h in enumerate(header) if _group_of(h) == g] for g in GROUPS}
    for g, cols in groups.items():
        if not cols:
            raise DataError(f"{path}: no {g}_* columns")
    if len(groups["human"]) != len(groups["next_human"]):
        raise DataError(
            f"{path}: {len(groups['human'])} human_* columns but {len(groups['next_human'])} next_human_* columns"
        )
    if not rows:
        raise DataError(f"{path}: no data rows")
    table = np.empty((len(rows), len(header)), dtype=np.float64)
    for r, row in enumerate(rows):
        if len(row) != len(header):
            raise DataError(f"{path}: line {r + 2} has {len(row)} fields, header has {len(header)}")
        for c, v in enumerate(row):
            try:
                table[r, c] = float(v)
            except ValueError:
                raise DataError(f"{path}: line {r + 2}, column '{header[c]}': '{v}' is not a number") from None
    ids = {}
    for col in ("user", "episode"):
        v = table[:, header.index(col)]
        if not np.all(np.isfinite(v)) or not np.all(v == np.round(v)):
            raise DataError(f"{path}: column '{col}' must hold integers")
        ids[col] = v.astype(np.int64)
    for u in np.unique(ids["user"]):
        if len(np.unique(ids["episode"][ids["user"] == u])) < 2:
            raise DataError(f"{path}: user {u} has a single episode; support and query need two or more")
    meta = {"source": str(path), "columns": {g: [header[i] for i in cols] for g, cols in groups.items()}}
    return Dataset(**{g: table[:, cols].astype(np.float32) for g, cols in groups.items()}, **ids, meta=meta)


def _group_of(col: str) -> str | None:
    if col.startswith(TARGET + "_"):
        return TARGET
    for g in INPUTS:
        if col.startswith(g + "_"):
            return g
    return None
