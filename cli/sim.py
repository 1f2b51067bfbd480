"""``hapbridge sim SCENARIO.toml --out DIR``: run a scenario in one process
(:mod:`hapbridge.offline`; the scenario's ``kind`` picks the runner).

It ends with the verdict (:mod:`hapbridge.analysis.verdict`: passive, bounded,
prediction lag, constraints, whatever the channel claims, and the warnings to read),
the files written (figures by name) and the command that opens ``run.rrd``. Exit
status 1 when the verdict fails (a non-finite value, not passive with PCs, a delayed
prediction, broken constraints), 2 for a bad scenario.

Example::

    hapbridge sim scenarios/table3_4_case2.toml --out out/case2 --duration 5
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hapbridge.analysis import verdict
from hapbridge.cli.view import closing_lines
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
    judged = verdict.scenario(summary)
    print(judged.line())
    for line in closing_lines(args.out, ["summary.json", *summary.get("files", [])]):
        print(line)
    return 0 if judged.passed else RESULT_FAILED
