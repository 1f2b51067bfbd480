"""A commit of the repository as an importable ``hapbridge`` package, for benches that run a
baseline tree beside this one (nothing is checked out in the repository: ``git archive``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def export_tree(commit: str, tmp: Path) -> Path:
    """``commit`` extracted below ``tmp``; returns the folder to put on ``PYTHONPATH`` (it holds a
    ``hapbridge`` link to the tree, which then imports instead of this one)."""
    tree = tmp / f"tree-{commit}"
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    pkgs = tmp / f"pkgs-{commit}"
    pkgs.mkdir()
    (pkgs / "hapbridge").symlink_to(tree)
    return pkgs
