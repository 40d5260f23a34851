"""Where checkpoints are: the shipped stems, and the two files of a stem. No torch, so that
settings and tools can name checkpoints without loading the model's libraries."""

import warnings
from pathlib import Path

SHIPPED = Path(__file__).parent / "checkpoints" / "default"
SHIPPED_WINDOW = SHIPPED.with_name("window")  # the window model served beside it: Reptile's, a person a bias
SHIPPED_HORIZON = SHIPPED.with_name("horizon")  # the window model tuned to forecast under a plan (models/horizon.py)
SHIPPED_OURS_WINDOW = SHIPPED.with_name("ours_window")  # ours with the window, served before it
# Shipped stems renamed in this release, still found under their old names until the next one.
RENAMED = {SHIPPED.with_name("history"): SHIPPED_OURS_WINDOW}


def paths(stem: str | Path) -> tuple[Path, Path]:
    """(NAME.safetensors, NAME.json) of a stem (a path with either suffix names the same stem)."""
    stem = Path(stem)
    if stem.suffix in (".json", ".safetensors"):
        stem = stem.with_suffix("")
    for old, new in RENAMED.items():  # models/checkpoints/NAME wherever the checkout or the image has it
        if stem.parts[-3:] == old.parts[-3:] and not stem.with_suffix(".json").exists():
            renamed = stem.with_name(new.name)
            warnings.warn(f"{stem} is now {renamed}; the old name goes next release", FutureWarning, stacklevel=2)
            stem = renamed
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")
