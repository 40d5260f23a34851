"""One module per method of the paper's Table I. `make(name)` builds one with the paper's settings
(§IV-B, implementation details); `TABLE_I` lists the rows in the paper's order."""

from models.adaptation import AdaptConfig
from models.methods.base import Method, MethodConfig
from models.methods.cavia import CAVIA, OursNoBiasReduction, OursNoInit
from models.methods.maml import ANIL, MAML
from models.methods.mrn import MAMLMRN
from models.methods.oracle import Oracle
from models.methods.ours import Ours
from models.methods.reptile import Reptile
from models.methods.supervised import FineTuned, Fixed

METHODS: dict[str, type[Method]] = {
    m.name: m
    for m in (Fixed, FineTuned, MAML, Reptile, MAMLMRN, ANIL, CAVIA, OursNoInit, OursNoBiasReduction, Ours, Oracle)
}
# Rows computed without training.
REFERENCE_ROWS = ("zero_velocity", "noise_floor")
TABLE_I = ("zero_velocity", *METHODS, "noise_floor")

# Multi-user methods take 5 users x 200 samples a meta-update; the others one user x 1,000.
_ONE_USER = {"maml", "maml_mrn", "anil", "cavia", "ours_no_bias_reduction"}
_POOLED = {"supervised_fixed", "supervised_finetuned"}
# Inner rates at evaluation: 0.05 for methods that adapt φ, 0.01 for those that adapt weights.
_PHI = {"cavia", "ours", "ours_no_ue_init", "ours_no_bias_reduction"}

# Chosen on training users only (docs/RESULTS.md, "Choosing λ1, λ2 and d").
LAMBDA_INIT, LAMBDA_BIAS, DECAY = 1.0, 1.0, 0.9


def config_for(name: str, **overrides) -> MethodConfig:
    k, n = (1, 1000) if name in _ONE_USER | _POOLED else (5, 200)
    adapt = AdaptConfig(steps=5, lr=0.05 if name in _PHI else 0.01, decay=DECAY if name in _PHI else 1.0)
    cfg = dict(k_users=k, n_support=n, n_query=n, adapt=adapt, lambda_init=LAMBDA_INIT, lambda_bias=LAMBDA_BIAS)
    return MethodConfig(**{**cfg, **overrides})


def trained_as(name: str) -> str:
    """The method whose training run `name` uses (fine-tuning evaluates the fixed model)."""
    return METHODS[name].checkpoint_of or name


def make(name: str, **overrides) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {sorted(METHODS)}")
    return METHODS[name](config_for(name, **overrides))


__all__ = ["METHODS", "REFERENCE_ROWS", "TABLE_I", "Method", "MethodConfig", "config_for", "make", "trained_as"]
