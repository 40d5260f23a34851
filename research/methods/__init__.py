"""One module per method of the paper's Table I. `make(name)` builds one with its settings from
`config.config_for`; `TABLE_I` lists the rows in the paper's order."""

from research.methods.base import Method
from research.methods.cavia import CAVIA, OursNoBiasReduction, OursNoInit
from research.methods.config import MethodConfig, config_for
from research.methods.maml import ANIL, MAML, MAMLAtTrainingRate
from research.methods.mrn import MAMLMRN
from research.methods.oracle import Oracle
from research.methods.ours import Ours, OursWithHistory
from research.methods.reptile import Reptile
from research.methods.supervised import FineTuned, Fixed

METHODS: dict[str, type[Method]] = {
    m.name: m
    for m in (
        Fixed,
        FineTuned,
        MAML,
        Reptile,
        MAMLMRN,
        ANIL,
        CAVIA,
        OursNoInit,
        OursNoBiasReduction,
        Ours,
        OursWithHistory,
        Oracle,
        MAMLAtTrainingRate,
    )
}
# Rows computed without training.
REFERENCE_ROWS = ("zero_velocity", "noise_floor")
DIAGNOSTICS = ("maml_at_training_rate",)  # evaluated in the learning curves only
TABLE_I = ("zero_velocity", *(m for m in METHODS if m not in DIAGNOSTICS), "noise_floor")


def trained_as(name: str) -> str:
    """The method whose training run `name` uses (fine-tuning evaluates the fixed model)."""
    return METHODS[name].checkpoint_of or name


def make(name: str, cfg: MethodConfig | None = None, **overrides) -> Method:
    """Method `name` with `cfg` (default: its settings from config_for, with `overrides`)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
    return METHODS[name](cfg or config_for(name, **overrides))


__all__ = ["METHODS", "REFERENCE_ROWS", "TABLE_I", "Method", "MethodConfig", "config_for", "make", "trained_as"]
