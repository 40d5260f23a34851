"""Where checkpoints are: the shipped stems, and the two files of a stem. No torch, so that
settings and tools can name checkpoints without loading the model's libraries."""

from pathlib import Path

SHIPPED = Path(__file__).parent / "checkpoints" / "default"
SHIPPED_HISTORY = SHIPPED.with_name("history")  # the same population, read through a window (H = 10)


def paths(stem: str | Path) -> tuple[Path, Path]:
    """(NAME.safetensors, NAME.json) of a stem (a path with either suffix names the same stem)."""
    stem = Path(stem)
    if stem.suffix in (".json", ".safetensors"):
        stem = stem.with_suffix("")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")
