"""Every repository path the documentation names exists: in docs/, the README and the
package's docstrings (a path that moved or never was is a reader sent nowhere)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOP = sorted(p.name for p in ROOT.iterdir() if not p.name.startswith(".") and p.name not in ("out", "__pycache__"))
"""The repository's top-level entries: a path naming one of them as its first component is a
repository path (``bridge/runtime/site.py``, ``docs/tdpc.md``, ``scenarios/``)."""
PACKAGE = ("analysis", "bench", "bridge", "cli", "control", "drivers", "models", "offline", "sim_devices")
PATH = re.compile(r"(?<![\w./~<{-])((?:[A-Za-z_][\w.@-]*/)+[\w.@*-]*|[\w-]+\.md)(?![\w/<{-])")
"""A slash-separated path, or a bare doc page ``name.md``; not one that goes on with a
placeholder (``configs/sim_<role>.toml``)."""
OUTPUTS = ("bench/results/",)
"""Folders of what a run writes (not in the repository: .gitignore)."""


def _texts():
    """(where, text) of every doc page, the README and every docstring of the package."""
    for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        yield str(p.relative_to(ROOT)), p.read_text()
    for pkg in PACKAGE:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(f.read_text())
            for node in ast.walk(tree):
                if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                    doc = ast.get_docstring(node, clean=False)
                    if doc:
                        yield f"{f.relative_to(ROOT)}:{getattr(node, 'lineno', 1)}", doc
    for f in sorted(ROOT.glob("*.py")):
        doc = ast.get_docstring(ast.parse(f.read_text()), clean=False)
        if doc:
            yield f.name, doc


def _exists(path: str) -> bool:
    path = path.rstrip(".,;:)").rstrip("/")
    if "*" in path:
        return any(ROOT.glob(path))
    if "/" not in path:                   # a bare doc page: in docs/ or at the root
        return (ROOT / "docs" / path).exists() or (ROOT / path).exists()
    return (ROOT / path).exists()


def _candidates(text: str):
    for m in PATH.finditer(text):
        p = m.group(1)
        first = p.split("/")[0]
        if "/" in p and first not in TOP and first != "spec":
            continue                      # not a repository path (out/case2, tcp/127.0.0.1:7447, ...)
        if p.startswith(OUTPUTS):
            continue
        yield p


def test_every_path_the_docs_name_exists():
    missing = []
    for where, text in _texts():
        for p in _candidates(text):
            if not _exists(p):
                missing.append(f"{where}: {p}")
    assert not missing, "\n".join(sorted(set(missing)))
