"""One module per method of the paper's Table I. `make(name)` builds one with its settings from
`config.config_for`; `TABLE_I` lists the rows in the paper's order. Every row that takes the
network's inputs also has a `NAME_window` variant reading the window (`WINDOW_ROWS`)."""

from research.methods.base import Method
from research.methods.cavia import CAVIA, OursNoBiasReduction, OursNoInit
from research.methods.config import WINDOWED, MethodConfig, config_for
from research.methods.maml import ANIL, MAML, MAMLAtTrainingRate
from research.methods.mrn import MAMLMRN
from research.methods.oracle import Oracle
from research.methods.ours import Ours, OursFromReptile
from research.methods.reptile import Reptile, ReptileBias
from research.methods.supervised import FineTuned, Fixed

PAPER_ROWS = (Fixed, FineTuned, MAML, Reptile, MAMLMRN, ANIL, CAVIA, OursNoInit, OursNoBiasReduction, Ours)


def with_window(cls: type[Method]) -> type[Method]:
    """`cls` reading the last H steps of each input block (models/window.py; H from config.py)
    instead of the current row only; its training, inner loop and evaluation are unchanged."""
    attrs = {"name": f"{cls.name}{WINDOWED}", "__doc__": f"{cls.__name__} with the window."}
    if cls.checkpoint_of:
        attrs["checkpoint_of"] = f"{cls.checkpoint_of}{WINDOWED}"
    return type(f"{cls.__name__}WithWindow", (cls,), attrs)


WINDOW_ROWS = tuple(with_window(m) for m in PAPER_ROWS)
# Candidates for the served model (docs/RESULTS.md, "The served model"), all with the window.
CANDIDATES = (with_window(ReptileBias), with_window(OursFromReptile))
METHODS: dict[str, type[Method]] = {
    m.name: m
    for m in (
        *PAPER_ROWS,
        WINDOW_ROWS[-1],
        Oracle,
        MAMLAtTrainingRate,
        *WINDOW_ROWS[:-1],
        with_window(MAMLAtTrainingRate),
        ReptileBias,
        OursFromReptile,
        *CANDIDATES,
    )
}
# Rows computed without training.
REFERENCE_ROWS = ("zero_velocity", "noise_floor")
DIAGNOSTICS = ("maml_at_training_rate", "maml_at_training_rate_window")  # evaluated in the learning curves only
# The paper's rows, ours with the window and the oracle (`--methods all`); then every row with the
# window (`--methods window`: Table I again, each ratio paired with ours_window).
TABLE_I = ("zero_velocity", *(m.name for m in PAPER_ROWS), "ours_window", "oracle", "noise_floor")
TABLE_I_WINDOW = ("zero_velocity", *(m.name for m in WINDOW_ROWS), "ours", "noise_floor")
SERVED = ("ours_window", "reptile_window", *(m.name for m in CANDIDATES))  # `--methods served`


def trained_as(name: str) -> str:
    """The method whose training run `name` uses (fine-tuning evaluates the fixed model)."""
    return METHODS[name].checkpoint_of or name


def make(name: str, cfg: MethodConfig | None = None, **overrides) -> Method:
    """Method `name` with `cfg` (default: its settings from config_for, with `overrides`)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
    return METHODS[name](cfg or config_for(name, **overrides))


__all__ = [
    "METHODS",
    "CANDIDATES",
    "REFERENCE_ROWS",
    "TABLE_I",
    "TABLE_I_WINDOW",
    "WINDOW_ROWS",
    "Method",
    "MethodConfig",
    "config_for",
    "make",
    "trained_as",
]
