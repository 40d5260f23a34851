"""Checkpoints: NAME.safetensors (tensors only) + NAME.json (everything to rebuild and use the
model). The model version is a digest of the weights file. Nothing is ever unpickled."""

import hashlib
import json
from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from models.adaptation import AdaptConfig
from models.contract import ContractError
from models.files import paths
from models.networks import FastAdaptNet, NetConfig
from models.normalization import Normalizer

FORMAT = 1


class CheckpointError(ContractError):
    """A checkpoint that is missing, corrupted, truncated or does not match its description."""


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save(stem, net: FastAdaptNet, norm: Normalizer, adapt: AdaptConfig, method: str, info: dict) -> str:
    """Write both files; returns the model version."""
    doc = {
        "method": method,
        "net": net.config.to_dict(),
        "uses_embedding": net.predictor.embedding_dim > 0,
        "uses_init_net": net.init_net is not None,
        "adaptation": adapt.to_dict(),
        "normalization": norm.to_dict(),
        **info,
    }
    return write(stem, net.state_dict(), doc)


def write(stem, tensors: dict, doc: dict) -> str:
    """Any model's two files: its tensors, then its JSON headed by the format, the version and the
    weights' digest. Returns the model version."""
    weights, meta = paths(stem)
    weights.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(weights))
    sha = digest(weights)
    doc = {"format": FORMAT, "model_version": sha[:16], "weights_sha256": sha, **doc}
    meta.write_text(json.dumps(doc, indent=2))
    return doc["model_version"]


def update_info(stem, **fields) -> None:
    """Add fields (e.g. an evaluation) to the JSON; the weights and so the version are unchanged."""
    _, meta = paths(stem)
    doc = json.loads(meta.read_text())
    doc.update(fields)
    meta.write_text(json.dumps(doc, indent=2))


def describe(stem) -> dict:
    """The checkpoint's JSON (dims, normalization, settings), without reading the weights."""
    weights, meta = paths(stem)
    for p in (weights, meta):
        if not p.exists():
            raise CheckpointError(f"{p}: no such file (a checkpoint is NAME.safetensors + NAME.json)")
    try:
        doc = json.loads(meta.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{meta}: not valid JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise CheckpointError(f"{meta}: format {got!r}, this code reads format {FORMAT}")
    return _renamed(doc)


def _renamed(doc: dict) -> dict:
    """A checkpoint written before the window was called so (`history` H, methods named
    NAME_history), read with today's names. Kept for one release."""
    training: dict = doc["training"] if isinstance(doc.get("training"), dict) else {}
    for block in (doc.get("net"), training.get("method_config", {}).get("widths")):
        if isinstance(block, dict) and "history" in block:
            block["window"] = block.pop("history")
    for d in (doc, training):
        if isinstance(d.get("method"), str):
            d["method"] = d["method"].replace("_history", "_window")
    return doc


def load(stem) -> tuple[FastAdaptNet, Normalizer, AdaptConfig, dict]:
    weights, meta = paths(stem)
    doc = describe(stem)
    sha = digest(weights)
    if sha != doc.get("weights_sha256"):
        raise CheckpointError(
            f"{weights}: digest {sha[:16]} does not match {doc.get('weights_sha256', '?')[:16]} in {meta.name}; "
            "the weights are corrupted, truncated or from another checkpoint"
        )
    try:
        tensors = load_file(str(weights))
        net = FastAdaptNet(NetConfig(**doc["net"]), doc["uses_embedding"], doc["uses_init_net"])
        net.load_state_dict(tensors, strict=True)
        norm = Normalizer.from_dict(doc["normalization"])
        adapt = AdaptConfig(**doc["adaptation"])
    except (SafetensorError, RuntimeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{weights}: does not match the network described in {meta.name} ({e})") from e
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net, norm, adapt, doc
