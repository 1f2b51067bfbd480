"""``hapbridge status``: what a running daemon is doing, read from its control socket:
its role, its peer -- paired with whom, or why there is none, the sentence its log says
(:meth:`hapbridge.bridge.runtime.site_log.SiteLog.story`) -- whether it is paired, steps,
safe state, watchdog trips, its session and boot, the peer's boot, the refusals by reason.

Examples::

    hapbridge status --socket out/demo/master/control.sock
    hapbridge status --config configs/lab_master.toml --json
"""

from __future__ import annotations

import argparse
import json

from hapbridge.bridge.runtime.control_socket import request
from hapbridge.cli.stop import add_target_arguments, target_socket
from hapbridge.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_target_arguments(p)
    p.add_argument("--json", action="store_true", help="print the daemon's JSON line as it is")


def run(args: argparse.Namespace) -> int:
    path = target_socket(args)
    answer = request(path, "status")
    try:
        status = json.loads(answer)
    except ValueError:
        raise ConfigError("socket", str(path), f"the daemon answered {answer[:200]!r}, not a status") from None
    if args.json:
        print(answer)
    else:
        width = max(len(k) for k in status)
        for key, value in status.items():
            print(f"{key:{width}s}  {value}")
    return 0
