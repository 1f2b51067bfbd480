"""``hapbridge sim SCENARIO.toml --out DIR``: run a scenario in one process.

The scenario's top-level ``kind`` (default ``"tdpc"``) chooses the runner in
:data:`RUNNERS`; each runner module defines
``run_scenario(data, *, source, out_dir, overrides) -> dict`` (the summary).

Example::

    hapbridge sim scenarios/table3_4_case2.toml --out out/case2 --duration 5
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from ..drivers.errors import ConfigError
from .scenario import load_toml

RUNNERS: dict[str, str] = {
    "tdpc": "hapbridge.bridge.sim_tdpc",       # chapter 3: n masters x m slaves, TDPC
    "mobile": "hapbridge.bridge.sim_mobile",   # chapters 5-6: cooperative mobile manipulators
    "arc": "hapbridge.bridge.sim_arc",         # chapter 7: ARC of one master and N mobile-manipulator slaves
}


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
    data = load_toml(args.scenario)
    kind = data.get("kind", "tdpc")
    if kind not in RUNNERS:
        raise ConfigError("kind", kind, f"must be one of {sorted(RUNNERS)}")
    module = importlib.import_module(RUNNERS[kind])
    overrides = {"duration_s": args.duration, "controller": args.controller,
                 "figures": not args.no_figures, "rrd": not args.no_rrd}
    summary = module.run_scenario(data, source=args.scenario, out_dir=args.out, overrides=overrides)
    print(f"summary: {args.out / 'summary.json'}")
    if summary.get("nonfinite_values") or summary.get("nonfinite_steps"):
        return 1
    return 0
