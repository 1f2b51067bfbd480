"""``hapbridge stop``: e-stop a running daemon through its control socket
(zero forces, devices closed, records and stats written, exit 0).

Examples::

    hapbridge stop --socket out/demo/master/control.sock
    hapbridge stop --config configs/lab_master.toml
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hapbridge.bridge.runtime.control_socket import request
from hapbridge.errors import ConfigError


def add_target_arguments(p: argparse.ArgumentParser) -> None:
    """The options naming a running daemon (shared with ``hapbridge status``)."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--socket", type=Path, help="the daemon's control socket")
    g.add_argument("--config", type=Path, help="the daemon's site config (its control_socket / out_dir)")
    p.add_argument("--out", type=Path, default=None, help="the --out the daemon was started with (with --config)")


def target_socket(args: argparse.Namespace) -> Path:
    """The control socket the options of :func:`add_target_arguments` name."""
    if args.socket is not None:
        return args.socket
    from hapbridge.bridge.config import load_site_config

    cfg = load_site_config(args.config, overrides={"out_dir": str(args.out) if args.out else None})
    return cfg.control_socket


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_target_arguments(p)
    p.add_argument("--status", action="store_true", help="print the daemon's status instead (as `hapbridge status`)")


def run(args: argparse.Namespace) -> int:
    """E-stop a running daemon (exit 0 when it acknowledged)."""
    path = target_socket(args)
    answer = request(path, "status" if args.status else "stop")
    print(answer)
    if not args.status and answer != "ok":
        raise ConfigError("socket", str(path), f"the daemon answered {answer!r} instead of ok")
    return 0
