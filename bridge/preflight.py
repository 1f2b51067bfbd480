"""Checks a site makes before it creates any file or opens any device.

Each check raises :class:`~hapbridge.errors.ConfigError` naming the key, the
value and what to do, so a daemon that cannot run says so at once (exit 2)
and leaves nothing behind -- in particular not a truncated recording of
another daemon that is already running with the same folder.

- :func:`check_out_dir`: the output folder is (or can be made) a writable
  folder: the deepest existing ancestor is a folder where a file can be
  created (tried with a temporary file that is removed again).
- :func:`check_control_socket`: no running daemon answers on the control socket.
- :func:`check_listen_ports`: the TCP ports this site listens on are free.
- :func:`check_site`: all three, in that order (what ``hapbridge run`` and the
  daemon call first).
"""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hapbridge.errors import ConfigError


def check_out_dir(path: Path, key: str = "out_dir") -> None:
    """Refuse an output folder that is not, and cannot become, a writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(key, str(path), "is not a folder (a file of that name exists); give a writable folder")
    ancestor = path
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(key, str(path), f"cannot be created: {ancestor} is not a folder; give a writable folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".hapbridge-write-test-", dir=ancestor)
    except OSError as exc:
        raise ConfigError(key, str(path), f"is not writable ({exc.strerror} in {ancestor}); give a writable "
                                          "folder") from None
    os.close(fd)
    os.unlink(probe)


def _alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def check_control_socket(path: Path) -> None:
    """Refuse a control socket a running daemon answers on."""
    path = Path(path)
    if (path.exists() or path.is_symlink()) and _alive(path):
        raise ConfigError("control_socket", str(path), "is in use by a running daemon; stop it first "
                                                       "(hapbridge stop --socket ...) or give another control_socket")


def listen_addresses(link: Mapping[str, Any], role: str) -> list[tuple[str, int]]:
    """The (host, port) TCP addresses a site's link listens on."""
    from hapbridge.bridge.net.links.tcp import DEFAULT_HOST, DEFAULT_PORT, parse_address

    kind = link.get("kind")
    out = []
    if kind == "tcp":
        listen = link.get("listen")
        if listen is None and link.get("connect") is None and role == "master":
            listen = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
        if listen is not None:
            out.append(parse_address("link.listen", listen))
    elif kind == "zenoh":
        from hapbridge.bridge.net.links.zenoh_link import DEFAULT_PEER_ENDPOINT

        endpoints = link.get("listen")
        if endpoints is None and not link.get("connect") and link.get("mode", "peer") == "peer" and role == "master":
            endpoints = [DEFAULT_PEER_ENDPOINT]
        for ep in [endpoints] if isinstance(endpoints, str) else (endpoints or []):
            proto, _, addr = ep.partition("/")
            if proto in ("tcp", "tls") and ":" in addr:
                out.append(parse_address("link.listen", addr.split("#")[0]))
    return out


def check_listen_ports(link: Mapping[str, Any], role: str) -> None:
    """Refuse a link whose listening TCP port is taken (another daemon, another program)."""
    for host, port in listen_addresses(link, role):
        if port == 0:
            continue
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        s = socket.socket(family, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ConfigError("link.listen", f"{host}:{port}", f"cannot be bound ({exc.strerror}): another daemon "
                                                              "or program holds the port; stop it or choose "
                                                              "another port") from None
        finally:
            s.close()


def check_site(cfg) -> None:
    """The start-up checks of a :class:`~hapbridge.bridge.config.SiteConfig`: output
    folder, control socket, listening ports (each raises :class:`ConfigError`)."""
    check_out_dir(cfg.out_dir, cfg.out_dir_key)
    check_control_socket(cfg.control_socket)
    check_listen_ports(cfg.link, cfg.role)
