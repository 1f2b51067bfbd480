"""The ``hapbridge`` command line.

Each sub-command lives in its own module, named in :data:`COMMANDS`, with two
functions: ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported only when their command runs, so ``hapbridge --help`` stays fast and a
broken optional piece breaks only its own command.

Example::

    hapbridge sim scenarios/table3_4_case2.toml --out out/case2
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hapbridge import __version__, logs
from hapbridge.errors import HapbridgeError
from hapbridge.logs import LEVELS

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("hapbridge.cli.run", "run one site's daemon from its config"),
    "check": ("hapbridge.cli.check", "could this site run? config, devices, link, real time, clock"),
    "stop": ("hapbridge.cli.stop", "e-stop a running daemon"),
    "status": ("hapbridge.cli.status", "show what a running daemon is doing"),
    "demo": ("hapbridge.cli.demo", "the two-site demo on simulated devices"),
    "audit": ("hapbridge.cli.audit", "passivity audit of a two-site run's records"),
    "router": ("hapbridge.cli.router", "open a zenoh router for multi-site labs"),
    "devices": ("hapbridge.cli.devices", "list, probe, home and calibrate devices"),
    "sim": ("hapbridge.cli.sim", "run a scenario in simulation (all ports in one process)"),
    "view": ("hapbridge.cli.view", "open a run's recordings in rerun (native, or the web viewer on loopback)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hapbridge", description="Haptic teleoperation bridge.")
    parser.add_argument("--version", action="version", version=f"hapbridge {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=LEVELS, help="log level on standard error (default INFO)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).add_arguments(p)
        except ImportError:
            p.set_defaults(_unavailable=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hapbridge`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    logs.configure(args.log_level)
    if getattr(args, "_unavailable", False):
        print(f"hapbridge: error: the {args.command!r} command is not available in this build", file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except HapbridgeError as exc:
        logs.report_error(f"hapbridge {args.command}: error: {exc}")
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"hapbridge {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        logs.close_files()


if __name__ == "__main__":
    sys.exit(main())
