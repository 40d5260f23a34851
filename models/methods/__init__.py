"""One module per method of the paper's Table I; `METHODS` maps the CLI names to them."""

from models.methods.base import Method, MethodConfig
from models.methods.ours import Ours

METHODS: dict[str, type[Method]] = {"ours": Ours}

__all__ = ["METHODS", "Method", "MethodConfig"]
