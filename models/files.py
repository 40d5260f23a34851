"""Where checkpoints are: the shipped stems, and the two files of a stem. No torch, so that
settings and tools can name checkpoints without loading the model's libraries."""

from pathlib import Path

SHIPPED = Path(__file__).parent / "checkpoints" / "default"
SHIPPED_WINDOW = SHIPPED.with_name("window")  # the window model served beside it: Reptile's, a person a bias
SHIPPED_HORIZON = SHIPPED.with_name("horizon")  # the window model tuned to forecast under a plan (models/horizon.py)
SHIPPED_HISTORY = SHIPPED.with_name("history")  # ours with the window, served before it (kept for one release)


def paths(stem: str | Path) -> tuple[Path, Path]:
    """(NAME.safetensors, NAME.json) of a stem (a path with either suffix names the same stem)."""
    stem = Path(stem)
    if stem.suffix in (".json", ".safetensors"):
        stem = stem.with_suffix("")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")
