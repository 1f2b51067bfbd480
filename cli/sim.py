"""``hapbridge sim SCENARIO.toml --out DIR``: run a scenario in one process
(:mod:`hapbridge.offline`; the scenario's ``kind`` picks the runner).

Example::

    hapbridge sim scenarios/table3_4_case2.toml --out out/case2 --duration 5
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hapbridge.errors import RESULT_FAILED
from hapbridge.offline import run_file


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--out", type=Path, required=True, help="output folder (summary.json, figures, run.rrd)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="override run.duration_s")
    p.add_argument("--controller", default=None,
                   help="override the controller (tdpc: none|tdpc-switching|tdpc-conventional; "
                        "arc: arc|force-feedback)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")


def run(args: argparse.Namespace) -> int:
    overrides = {"duration_s": args.duration, "controller": args.controller,
                 "figures": not args.no_figures, "rrd": not args.no_rrd}
    summary = run_file(args.scenario, args.out, overrides)
    print(f"summary: {args.out / 'summary.json'}")
    if summary.get("nonfinite_values") or summary.get("nonfinite_steps"):
        return RESULT_FAILED
    return 0
