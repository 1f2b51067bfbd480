"""``hapbridge router``: open a zenoh router for multi-site labs.

Sites whose PCs cannot reach each other directly (different subnets, a NAT, a
firewall that only lets one port through) run their links in
``mode = "client"`` and connect to one router both can reach; see
``docs/protocol.md`` ("Multi-site layout"). The router is a zenoh session in
``router`` mode opened from Python (no separate zenohd binary), with multicast
scouting off, listening on explicit endpoints only (default loopback).

Example::

    hapbridge router --listen tcp/127.0.0.1:7447
    hapbridge router --listen tcp/10.0.0.1:7447 --listen tcp/192.168.5.1:7447 --lease-ms 500

It runs until SIGINT or SIGTERM and exits 0.
"""

from __future__ import annotations

import signal
import sys
import threading

from hapbridge.errors import ConfigError, LinkError

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def open_router(listen: list[str], connect: list[str] = (), *, lease_ms: int = 500, tls: dict | None = None):
    """Open and return a zenoh session in router mode (close it to stop).

    Raises
    ------
    ConfigError
        Bad endpoints or lease.
    LinkError
        zenoh could not open (e.g. the port is taken).
    """
    import zenoh

    from hapbridge.bridge.net.links.zenoh_link import build_config, check_endpoints

    listen = check_endpoints("router.listen", list(listen), tls=tls is not None)
    connect = check_endpoints("router.connect", list(connect), tls=tls is not None)
    if not listen:
        raise ConfigError("router.listen", listen, "needs at least one endpoint")
    if not 50 <= lease_ms <= 60000:
        raise ConfigError("router.lease_ms", lease_ms, "must be 50..60000")
    cfg = build_config(mode="router", listen=listen, connect=connect, multicast_scouting=False,
                       lease_ms=lease_ms, keep_alive=4, tls=tls)
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # zenoh.ZError
        raise LinkError(f"router: cannot open on {listen}: {exc}") from None


def main(listen: list[str], connect: list[str] = (), *, lease_ms: int = 500, tls: dict | None = None,
         stop: threading.Event | None = None) -> int:
    """Run a router until ``stop`` is set (or SIGINT/SIGTERM in the main thread)."""
    stop = stop or threading.Event()
    session = open_router(listen, connect, lease_ms=lease_ms, tls=tls)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"hapbridge router: zid {session.zid()} listening on {', '.join(listen)}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        session.close()
    print("hapbridge router: stopped", file=sys.stderr, flush=True)
    return 0


