"""Every method's settings, in one place: train, evaluate, assess, the benchmarks and the
checkpoint's JSON all read `config_for`. Paper §IV-B, "Implementation details", unless noted."""

from dataclasses import asdict, dataclass, field, fields, replace

from models.adaptation import AdaptConfig
from models.networks import NetConfig
from models.normalization import TARGETS

# Not given by the paper; chosen on training users only (docs/RESULTS.md, "Choosing λ1, λ2 and d").
LAMBDA_INIT, LAMBDA_BIAS, DECAY = 1.0, 1.0, 0.9
# Not in the paper: the window of every NAME_window method, chosen for ours on training
# users only (scripts/choose_window.sh; docs/RESULTS.md, "A model that sees intention").
WINDOW_STEPS = 10
WINDOWED = "_window"  # the suffix of a method's windowed variant
# Not in the paper: reptile_bias's rate on the bias of integrating layer 2 (5 SGD steps), chosen on
# training users only (research/bias_choice.py, docs/bias_choice.json: 0.8 % gain at 0.01, 18.4 %
# from 1 on), and the share of ours_from_reptile's meta-updates trained as Reptile.
BIAS_LR, REPTILE_START = 1.0, 0.5


@dataclass(frozen=True)
class Widths:
    """The network's layer sizes (NetConfig less the data's dims). φ has 32 entries (paper)."""

    embedding_dim: int = 32
    state_width: int = 64
    robot_width: int = 32
    human_width: int = 32
    hidden: int = 128
    encoder_hidden: int = 128
    window: int = 1  # steps of each input block the network sees (1: the paper's one-step input)

    def net_config(self, dims: dict[str, int]) -> NetConfig:
        return NetConfig(dims["state"], dims["robot"], dims["human"], **asdict(self))


@dataclass(frozen=True)
class MethodConfig:
    k_users: int  # users per meta-update
    n_support: int  # support samples per user in a meta-update
    n_query: int
    train_adapt: AdaptConfig  # the inner loop during meta-training
    adapt: AdaptConfig  # the inner loop at evaluation and serving: the checkpoint's "adaptation"
    outer_lr: float = 1e-3
    lambda_init: float = LAMBDA_INIT  # λ1: pulls the initialization network toward the adapted φ′
    lambda_bias: float = LAMBDA_BIAS  # λ2: pushes the mean adapted φ′ toward zero
    target: str = "residual"  # or "position"; the step y − human measured better (docs/RESULTS.md)
    widths: Widths = field(default_factory=Widths)
    # With a window: the fraction of query rows trained with their row alone repeated (what
    # the service reads from a client that sends no recent rows); 0 in the paper's protocol.
    window_dropout: float = 0.0
    # ours_from_reptile: the fraction of the meta-updates trained as Reptile before Algorithm 1.
    reptile_start: float = 0.0

    def __post_init__(self):
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if not 0 <= self.window_dropout < 1:
            raise ValueError(f"window_dropout must be in [0, 1), got {self.window_dropout}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MethodConfig":
        d = dict(d)
        d["train_adapt"], d["adapt"] = AdaptConfig(**d["train_adapt"]), AdaptConfig(**d["adapt"])
        d["widths"] = Widths(**d["widths"])
        return cls(**d)


# Methods that adapt φ take 0.05 in both phases, with decay; those that adapt layer weights take
# 0.01, except that MAML and ANIL train with 0.003. MAML + MRN (PAML) is not in that exception.
_PHI = {"cavia", "ours", "ours_no_ue_init", "ours_no_bias_reduction", "ours_from_reptile"}
_SLOW_TRAINING = {"maml", "anil", "maml_at_training_rate"}
# Methods that use several users per meta-update take 200 samples from each of 5 users; the other
# meta-learners one user's 1,000, and the supervised baselines 1,000 pooled rows.
_SEVERAL_USERS = {"reptile", "reptile_bias", "ours", "ours_no_ue_init", "ours_from_reptile", "oracle"}

# The names a caller (the CLI's flags) may override, and what each sets.
OVERRIDES = (
    "k_users",
    "n_support",
    "n_query",
    "outer_lr",
    "lambda_init",
    "lambda_bias",
    "target",
    "window_dropout",
    "reptile_start",
    "inner_steps",  # both inner loops
    "decay",  # both inner loops
    "inner_lr",  # evaluation and serving
    "train_inner_lr",  # meta-training
    *(f.name for f in fields(Widths)),
)


def config_for(name: str, **overrides) -> MethodConfig:
    """The settings of method `name`, with `overrides` (names from OVERRIDES) applied. A windowed
    variant (NAME_window) has NAME's settings and the window."""
    windowed = name.endswith(WINDOWED)
    name = name.removesuffix(WINDOWED)
    k, n = (5, 200) if name in _SEVERAL_USERS else (1, 1000)
    lr = 0.05 if name in _PHI else 0.01
    decay = DECAY if name in _PHI else 1.0
    adapt = AdaptConfig(steps=5, lr=lr, decay=decay)
    train_adapt = replace(adapt, lr=0.003) if name in _SLOW_TRAINING else adapt
    if name == "maml_at_training_rate":  # evaluated at that rate too
        adapt = train_adapt
    if name == "reptile_bias":  # a person's 128 bias floats, at the rate chosen on training users
        adapt = replace(adapt, lr=BIAS_LR)
    widths = Widths(window=WINDOW_STEPS if windowed else 1)
    warm = {"reptile_start": REPTILE_START} if name == "ours_from_reptile" else {}
    return override(MethodConfig(k, n, n, train_adapt, adapt, widths=widths, **warm), **overrides)


def override(cfg: MethodConfig, **overrides) -> MethodConfig:
    unknown = sorted(set(overrides) - set(OVERRIDES))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; choose from {list(OVERRIDES)}")
    o = dict(overrides)
    both = {k: o.pop(k) for k in ("inner_steps", "decay") if k in o}
    both = {"steps" if k == "inner_steps" else k: v for k, v in both.items()}
    adapt = replace(cfg.adapt, **both, **({"lr": o.pop("inner_lr")} if "inner_lr" in o else {}))
    train_adapt = replace(cfg.train_adapt, **both, **({"lr": o.pop("train_inner_lr")} if "train_inner_lr" in o else {}))
    widths = replace(cfg.widths, **{k: o.pop(k) for k in list(o) if k in {f.name for f in fields(Widths)}})
    return replace(cfg, **o, adapt=adapt, train_adapt=train_adapt, widths=widths)
