"""The import map of service/: how many imports each layer makes of each layer, at run time
(imports under `if TYPE_CHECKING:` left out), and the upward ones (a layer importing one above
it). The layers are those of the import contract in pyproject.toml.

    python scripts/import_map.py [ROOT]     # ROOT: a checkout (default: this one)
"""

import ast
import sys
from collections import Counter
from pathlib import Path

LAYERS = ["cli", "app", "start", "http", "domain", "store", "base"]
BASE = {"errors", "settings", "metrics", "values"}


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "service" or len(parts) < 2:
        return None
    return "base" if parts[1] in BASE else parts[1] if parts[1] in LAYERS else None


def run_time_imports(tree: ast.Module):
    """The imported module names, skipping `if TYPE_CHECKING:` blocks."""
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING":
            node.body = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield from (f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def main(root: Path) -> None:
    arrows: Counter[tuple[str, str]] = Counter()
    for path in sorted((root / "service").rglob("*.py")):
        module = ".".join(path.relative_to(root).with_suffix("").parts)
        source = layer_of(module)
        targets = {layer_of(m) for m in run_time_imports(ast.parse(path.read_text()))}
        for target in targets - {None, source}:
            arrows[(source, target)] += 1
    print("| from \\ to | " + " | ".join(LAYERS) + " |")
    print("|---" * (len(LAYERS) + 1) + "|")
    for a in LAYERS:
        print(f"| {a} | " + " | ".join(str(arrows[(a, b)] or "") for b in LAYERS) + " |")
    up = sum(n for (a, b), n in arrows.items() if LAYERS.index(b) < LAYERS.index(a))
    print(f"\nmodules importing a layer above their own: {up}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1])
