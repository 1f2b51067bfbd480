"""Links between sites behind one interface, and the factory that builds them
from a site config's ``[link]`` table.

Example::

    from hapbridge.bridge.net.links import make_link
    link = make_link({"kind": "tcp", "listen": "127.0.0.1:7450"}, role="master")
    link.set_handler(lambda data, recv_ns: ...)
    link.open()
    link.send(frame_bytes)
    link.close()

``[link]`` keys (all validated; unknown keys are refused by name)::

    kind = "zenoh"          # "zenoh" (DEFAULT_LINK) | "tcp" | "inproc"
    namespace = "lab"       # zenoh key expressions: hapbridge/<namespace>/<session>/m2s|s2m
    session_id = 0          # u32; part of the key expressions (and of the frames)
    # zenoh
    mode = "peer"           # "peer" | "client" (to a `hapbridge router`)
    listen = ["tcp/127.0.0.1:7447"]   # zenoh endpoints this site listens on
    connect = ["tcp/10.0.0.2:7447"]   # zenoh endpoints this site connects to
    multicast_scouting = false
    lease_ms = 500          # peer loss noticed after ~lease (zenoh default is 10 s)
    keep_alive = 4          # keep-alives per lease
    tls = { root_ca = "ca.pem", cert = "site.pem", key = "site.key", mutual = true }
    # tcp
    listen = "127.0.0.1:7450"   # or connect = "127.0.0.1:7450" (exactly one)
    reconnect_max_s = 2.0       # back-off ceiling of the connecting side
    # inproc
    name = "demo"           # both roles of one name in one process are paired
    # any kind: authenticate every frame with a pre-shared key (both sites the same file)
    psk_file = "lab.psk"    # 32+ random bytes as hex: python -c "import secrets; print(secrets.token_hex(32))"
    # any kind: injected faults (tests, demos)
    faults = { loss = 0.01, duplicate = 0.0, reorder = 0.0, delay_s = 0.0, seed = 1, direction = "send" }

``role`` is "master" or "slave": the master site publishes ``m2s`` and
subscribes ``s2m`` (zenoh); with TCP and no address given the master listens
and the slave connects on 127.0.0.1:7450.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from typing import Any

from hapbridge.bridge.net.links.base import Handler, Link
from hapbridge.errors import ConfigError
from hapbridge.validate import Table

KINDS: dict[str, str] = {
    "zenoh": "hapbridge.bridge.net.links.zenoh_link",
    "tcp": "hapbridge.bridge.net.links.tcp",
    "inproc": "hapbridge.bridge.net.links.inproc",
}
"""Link kind name -> module defining ``from_config(table, role) -> Link``."""

ROLES = ("master", "slave")

DEFAULT_LINK = "zenoh"
"""The link a site uses when its config names none (and the demo's default): the
product's default, as a lab would run it."""


def make_link(cfg: Mapping[str, Any], role: str = "master", *, path: str = "link") -> Link:
    """Build (not open) a link from a ``[link]`` table.

    Parameters
    ----------
    cfg : mapping
        The ``[link]`` table as a plain dict.
    role : {"master", "slave"}
    path : str
        Dotted path of the table, used in error messages.

    Raises
    ------
    ConfigError
        Naming the key, the value and the rule.
    """
    if role not in ROLES:
        raise ConfigError("role", role, f"must be one of {list(ROLES)}")
    t = Table(cfg, path)
    kind = t.string("kind", DEFAULT_LINK, choices=sorted(KINDS))
    namespace_of(t)
    t.integer("session_id", 0, minimum=0, maximum=(1 << 32) - 1)
    psk_of(t)
    faults_cfg = t.table("faults", required=False) if t.has("faults") else None
    module = importlib.import_module(KINDS[kind])
    link = module.from_config(t, role)
    t.reject_unknown()
    if faults_cfg is not None:
        from hapbridge.bridge.net.links.faults import FaultyLink

        link = FaultyLink.from_config(link, faults_cfg)
    return link


def psk_of(t: Table | Mapping[str, Any]) -> bytes | None:
    """The pre-shared key named by ``psk_file`` (None without one).

    The file holds at least 32 bytes as hexadecimal digits (whitespace ignored).
    """
    if not isinstance(t, Table):
        t = Table(t, "link")
    path = t.raw("psk_file", None)
    if path is None:
        return None
    if not isinstance(path, str) or not os.path.isfile(path):
        raise ConfigError(t.key("psk_file"), path, "must be the path of an existing key file")
    try:
        text = "".join(open(path, encoding="ascii").read().split())
        key = bytes.fromhex(text)
    except (OSError, UnicodeDecodeError, ValueError):
        raise ConfigError(t.key("psk_file"), path, "must hold the key as hexadecimal digits") from None
    if len(key) < 32:
        raise ConfigError(t.key("psk_file"), path, f"holds {len(key)} bytes; a key needs at least 32 "
                                                   "(python -c \"import secrets; print(secrets.token_hex(32))\")")
    return key


def namespace_of(t: Table) -> str:
    """The validated namespace (non-empty, no key-expression wildcards)."""
    ns = t.string("namespace", "lab")
    if not ns or any(c in ns for c in "*$?#/ ") or ns.startswith("@"):
        raise ConfigError(t.key("namespace"), ns, "must be a non-empty word without '/', '*', '$', '?', '#', spaces")
    return ns


__all__ = ["DEFAULT_LINK", "Handler", "KINDS", "Link", "ROLES", "make_link"]
