"""The docs and the docstrings name only paths that exist, and every relative link of a doc resolves."""

import ast
import re
from pathlib import Path

from models.files import RENAMED

ROOT = Path(__file__).parent.parent
TOP = ("models", "service", "research", "bench", "tests", "docs", "airhockey", "clients", "migrations", "scripts")
PATH = re.compile(r"(?<![\w./-])((?:" + "|".join(TOP) + r")/[\w./*{}-]*[\w*}])")
FILE_TYPES = {"py", "json", "toml", "md", "db", "png", "html", "js"}  # `x.py` is a file, not a name
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _docs() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _sources() -> list[Path]:
    return [p for top in TOP if top not in ("docs",) for p in sorted((ROOT / top).rglob("*.py"))]


def _exists(path: str) -> bool:
    """A file or folder, a checkpoint's stem (`NAME` for NAME.json) or its old name still kept, or
    `module.name` of a module."""
    p = ROOT / path
    module = p.with_suffix(".py") if p.suffix and not p.suffix[1:].isdigit() else None
    kept = any(p.parts[-3:] == old.parts[-3:] for old in RENAMED)
    return p.exists() or p.with_suffix(".json").exists() or kept or (module is not None and module.exists())


def _missing(text: str) -> set[str]:
    gone = set()
    for path in PATH.findall(text):
        if "{" in path or "NNNN" in path or "NAME" in path:  # a pattern (`NNNN_what.py`), not a path
            continue
        if not (any(ROOT.glob(path)) if "*" in path else _exists(path)):
            gone.add(path)
    return gone


def test_every_path_a_doc_names_exists():
    gone = {f"{doc.relative_to(ROOT)}: {p}" for doc in _docs() for p in _missing(doc.read_text())}
    assert not gone, sorted(gone)


def test_every_relative_link_of_a_doc_resolves():
    broken = set()
    for doc in _docs():
        for target in LINK.findall(doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                broken.add(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, sorted(broken)


def test_every_path_a_docstring_or_comment_names_exists():
    gone = {f"{src.relative_to(ROOT)}: {p}" for src in _sources() for p in _missing(src.read_text())}
    assert not gone, sorted(gone)


def test_the_architecture_page_names_every_module_of_the_service_layers():
    """Each layer's row of docs/ARCHITECTURE.md names every module of its folder (a new module
    without its line in the map fails here)."""
    lines = (ROOT / "docs" / "ARCHITECTURE.md").read_text().splitlines()
    rows = {line.split("|")[2].strip(" `"): line for line in lines if line.startswith("| ") and line.count("|") >= 4}
    for folder in ("service/domain/", "service/store/", "service/http/", "service/start/"):
        named = set(re.findall(r"`([\w/]+\.py)`", rows[folder]))
        modules = {p.name for p in (ROOT / folder).glob("*.py") if p.name != "__init__.py"}
        assert modules <= {Path(n).name for n in named}, f"{folder}: {sorted(modules - named)} not on the page"


def test_every_module_name_on_the_architecture_page_is_defined_there():
    """A `module.name` of docs/ARCHITECTURE.md (`queries.add_embedding`) names a module of the
    project and what it defines (a function, a class, a method, a constant, or a submodule): a
    rename leaves no old name on the page."""
    defined: dict[str, set[str]] = {}
    for src in _sources():
        module = src.parent if src.name == "__init__.py" else src.with_suffix("")
        defined.setdefault(module.parent.name, set()).add(module.name)  # a package's modules
        names = defined.setdefault(module.name, set())
        for node in ast.walk(ast.parse(src.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                names.add(node.name)
            elif isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                names |= {t.id for t in targets if isinstance(t, ast.Name)}
    spans = [s for s in re.findall(r"`([^`]+)`", (ROOT / "docs" / "ARCHITECTURE.md").read_text()) if s[0] != "["]
    named = {m.groups() for s in spans for m in re.finditer(r"(?<![\w./])([a-z_]\w*)\.([A-Za-z_]\w*)\b(?!\.\w)", s)}
    wrong = {f"{a}.{b}" for a, b in named if b not in FILE_TYPES and b not in defined.get(a, ())}
    assert not wrong, sorted(wrong)
