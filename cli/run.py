"""``hapbridge run --config SITE.toml``: one site's daemon (:mod:`hapbridge.bridge.runtime.daemon`).

A run started by hand logs into ``OUT/daemon.log`` as well as on standard
error (:func:`hapbridge.logs.log_to_file`); under systemd the journal keeps the
log instead. The service passes ``--control-socket`` to put the socket under
its runtime directory (``/run/hapbridge/SITE/control.sock``).

The whole config is checked before anything is created: the file itself
(:func:`hapbridge.validate.read_bounded`: a regular file or a pipe, at most
256 KiB), every key, then the devices, the link and the site built and dropped
(:func:`hapbridge.bridge.preflight.check_buildable`); only then ``daemon.log``.
After a clean stop it prints the summary, the verdict
(:func:`hapbridge.analysis.verdict.site_run`), the files written and the command
that opens the recording.

Example::

    hapbridge run --config configs/sim_master.toml --out out/master --duration 10
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hapbridge import logs
from hapbridge.bridge import preflight
from hapbridge.bridge.config import load_site_config
from hapbridge.bridge.runtime.daemon import main


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="the site config (TOML)")
    p.add_argument("--out", type=Path, default=None, help="output folder (overrides out_dir)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (overrides loop.duration_s)")
    p.add_argument("--control-socket", type=Path, default=None, metavar="PATH",
                   help="the control socket (overrides control_socket; default OUT/control.sock)")
    p.add_argument("--quiet", action="store_true", help="no summary line at the end")


def load_checked(config: Path, overrides: dict):
    """The site config of ``config``, refused (:class:`~hapbridge.errors.ConfigError`, exit 2)
    unless every part is valid and the site could start: the file, every key, the output
    folder, control socket and ports, then the devices, the link and the site built and
    dropped. Creates nothing."""
    cfg = load_site_config(config, overrides=overrides)
    preflight.check_site(cfg)  # before the log file: a refused run leaves nothing behind, truncates no log
    preflight.check_buildable(cfg)  # device options and [link] too: nothing is created before all is valid
    return cfg


def run(args: argparse.Namespace) -> int:
    cfg = load_checked(args.config, {
        "out_dir": str(args.out) if args.out else None, "duration_s": args.duration,
        "control_socket": str(args.control_socket) if args.control_socket else None})
    if not logs.under_journald():
        logs.log_to_file(cfg.out_dir / "daemon.log")
    if cfg.link["kind"] == "zenoh":
        logs.route_zenoh()
    code = main(cfg, quiet=args.quiet)
    if not args.quiet:
        for line in closing(cfg.out_dir):
            print(line)
    return code


def closing(out_dir: Path) -> list[str]:
    """The verdict of the site's run (from the stats.json it just wrote), the files, the
    command that opens the recording."""
    import json

    from hapbridge.analysis.verdict import site_run
    from hapbridge.cli.view import SITE_FILES, closing_lines

    try:
        stats = json.loads((out_dir / "stats.json").read_text())
    except (OSError, ValueError) as exc:
        return [f"verdict: not judged: {out_dir / 'stats.json'} cannot be read ({exc})"]
    return [site_run(stats).line(), *closing_lines(out_dir, list(SITE_FILES))]
