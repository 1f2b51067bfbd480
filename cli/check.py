"""``hapbridge check --config SITE.toml``: could this site run, and if not, why and what to do.

Validates the config, then checks what the daemon will meet, in its order
(:func:`hapbridge.bridge.preflight.run_checks`): the output folder, the control
socket and the listening ports; the link (built; the peer answers); every device
built, opened in the configured state (never active: no force) and read for a
second at the loop's rate (measured rate, position and force ranges, faults);
SCHED_FIFO and memory locking; the clock source. Each line is ``ok``, ``warn``
(it would run, worse than it could) or ``FAIL`` (it would not run), with the fix.

Exit status: 0 when the site could run (warnings allowed), else the status
``hapbridge run`` would exit with (2 configuration, 3 device, 4 link; the
table is in docs/lab.md).

Example::

    hapbridge check --config configs/lab_slave.toml
    hapbridge check --config configs/sim_master.toml --seconds 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hapbridge.bridge import preflight
from hapbridge.bridge.config import load_site_config
from hapbridge.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="the site config (TOML)")
    p.add_argument("--out", type=Path, default=None, help="the --out the site will run with (overrides out_dir)")
    p.add_argument("--control-socket", type=Path, default=None, metavar="PATH",
                   help="the control socket it will use (the service: /run/hapbridge/SITE/control.sock)")
    p.add_argument("--seconds", type=float, default=1.0, metavar="S", help="how long to read the devices (default 1)")
    p.add_argument("--peer-timeout", type=float, default=1.0, metavar="S",
                   help="how long to wait for the peer's TCP answer (default 1)")


def main(cfg, *, seconds: float = 1.0, peer_timeout_s: float = 1.0, out=None) -> int:
    """Run the checks on a loaded site config, print them, return the exit status."""
    out = out or sys.stdout
    what = f"a simulated {cfg.plant.kind} plant" if cfg.plant is not None else f"{len(cfg.devices)} device(s)"
    print(f"hapbridge check {cfg.source} ({cfg.role} site, session {cfg.session}, {what}, link "
          f"{cfg.link.get('kind')}); reading the devices for {seconds:g} s ...", file=out, flush=True)
    print(f"  {preflight.OK:<4}  config: valid", file=out)
    findings = preflight.run_checks(cfg, seconds=seconds, peer_timeout_s=peer_timeout_s)
    for f in findings:
        print(f"  {f.level:<4}  {f.what}: {f.detail}", file=out)
        if f.fix and f.level != preflight.OK:
            print(f"        fix: {f.fix}", file=out)
    code = preflight.exit_code(findings)
    n_fail = sum(f.level == preflight.FAIL for f in findings)
    n_warn = sum(f.level == preflight.WARN for f in findings)
    if code:
        print(f"result: the site would not run (exit {code}): {n_fail} failure(s), {n_warn} warning(s)", file=out)
    else:
        print(f"result: the site could run; {n_warn} warning(s)", file=out)
    return code


def run(args: argparse.Namespace) -> int:
    for flag, v in (("--seconds", args.seconds), ("--peer-timeout", args.peer_timeout)):
        if not (v > 0 and v <= 60):
            raise ConfigError(flag, v, "must be > 0 and <= 60 s")
    cfg = load_site_config(args.config, overrides={
        "out_dir": str(args.out) if args.out else None,
        "control_socket": str(args.control_socket) if args.control_socket else None})
    return main(cfg, seconds=args.seconds, peer_timeout_s=args.peer_timeout)
