"""`fastadapt export`: a trained checkpoint saved as another method that evaluates the same
training run (research/methods, `checkpoint_of`), so it serves that method's adaptation: the
weights, and so the model version, are unchanged; the adaptation settings and the method are the
new method's (e.g. Reptile's weights served as reptile_bias, a person's bias adapted)."""

from dataclasses import replace
from pathlib import Path

from models import checkpoint
from research.methods import config_for, trained_as
from research.methods.config import MethodConfig


def export(stem: str | Path, method: str, out: str | Path) -> str:
    """Returns the model version; ValueError where `method` is not evaluated from this training."""
    net, norm, _, doc = checkpoint.load(stem)
    if trained_as(method) != doc["method"]:
        raise ValueError(f"{method} evaluates {trained_as(method)}'s training, not {doc['method']}'s")
    # The settings it was trained with (its widths, any override), with the new method's adaptation.
    cfg = replace(MethodConfig.from_dict(doc["training"]["method_config"]), adapt=config_for(method).adapt)
    info = {k: doc[k] for k in ("training", "evaluation") if k in doc}
    info["training"] = {**info["training"], "method_config": cfg.to_dict()}
    info["exported_from"] = {"checkpoint": str(stem), "method": doc["method"], "model_version": doc["model_version"]}
    info.pop("evaluation", None)  # the old method's numbers: `fastadapt assess --record` writes the new one's
    return checkpoint.save(out, net, norm, cfg.adapt, method, info)
