"""Compare two sets of ``hapbridge sim`` summaries leaf by leaf.

Every number of ``summary.json`` (nested dicts and lists walked down to their
leaves) in folder A is compared with the same leaf in folder B by its relative
difference ``|a - b| / max(|a|, |b|)`` (0 when both are 0; exact equality for
strings, booleans and None). The timing leaves (wall time, real-time factors,
per-phase costs) and the bookkeeping ones (``source``, ``files``) are left out:
they differ from run to run.

Usage::

    python -m bench.compare_summaries REF_DIR NEW_DIR [--rtol 1e-9] [--names a b ...]

``REF_DIR`` and ``NEW_DIR`` hold one folder per scenario with its
``summary.json`` (``hapbridge sim SCENARIO --out REF_DIR/<name>``). Prints every
leaf beyond ``rtol`` (and every leaf present on one side only) per scenario,
then one line per scenario; exits 1 when any leaf differs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

IGNORED = {"wall_time_s", "realtime_factor", "realtime_factor_total", "total_wall_time_s", "output_time_s",
           "cost_per_step_us", "source", "files", "realtime_factor_basis"}
"""Leaves (by key, at any depth) that measure this run's speed or where it ran, not its result."""


def leaves(x, path: str = ""):
    """``(path, value)`` for every leaf of nested dicts and lists, skipping :data:`IGNORED` keys."""
    if isinstance(x, dict):
        for k, v in x.items():
            if k not in IGNORED:
                yield from leaves(v, f"{path}.{k}" if path else k)
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from leaves(v, f"{path}[{i}]")
    else:
        yield path, x


def rel_diff(a, b) -> float:
    """Relative difference of two leaves (inf for a type or string mismatch, 0 when equal)."""
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        return 0.0 if a == b else math.inf
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def compare(ref: dict, new: dict, rtol: float) -> list[tuple[str, object, object, float]]:
    """The leaves whose relative difference exceeds ``rtol``: (path, ref, new, difference)."""
    a, b = dict(leaves(ref)), dict(leaves(new))
    out = []
    for path in sorted(a.keys() | b.keys()):
        if path not in a or path not in b:
            out.append((path, a.get(path, "<absent>"), b.get(path, "<absent>"), math.inf))
            continue
        d = rel_diff(a[path], b[path])
        if d > rtol:
            out.append((path, a[path], b[path], d))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.compare_summaries", description=__doc__.splitlines()[0])
    p.add_argument("ref", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--rtol", type=float, default=1e-9)
    p.add_argument("--names", nargs="*", help="scenario folders to compare (default: every one in REF)")
    args = p.parse_args(argv)
    names = args.names or sorted(d.name for d in args.ref.iterdir() if (d / "summary.json").exists())
    any_diff = False
    lines = []
    for name in names:
        ref = json.loads((args.ref / name / "summary.json").read_text())
        new_file = args.new / name / "summary.json"
        if not new_file.exists():
            lines.append(f"{name}: no summary in {args.new}")
            any_diff = True
            continue
        diffs = compare(ref, json.loads(new_file.read_text()), args.rtol)
        n = sum(1 for _ in leaves(ref))
        worst = max((d for *_, d in diffs), default=0.0)
        lines.append(f"{name}: {len(diffs)} of {n} leaves differ beyond {args.rtol:g}"
                     + (f" (largest relative difference {worst:.3g})" if diffs else ""))
        if diffs:
            any_diff = True
            print(f"== {name}")
            for path, a, b, d in diffs:
                print(f"   {path}: {a!r} -> {b!r} (rel {d:.3g})")
    print("\n".join(lines))
    return 1 if any_diff else 0


if __name__ == "__main__":
    sys.exit(main())
