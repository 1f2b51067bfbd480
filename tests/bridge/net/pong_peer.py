"""A peer site in its own process for the link tests: answers PINGs with PONGs
and echoes SAMPLES frames back (same payload, its own send time).

Run: python pong_peer.py '<link config as JSON>' [role]
Prints "ready" once the link is open; exits when stdin closes or on SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.links import make_link


def main() -> int:
    cfg = json.loads(sys.argv[1])
    role = sys.argv[2] if len(sys.argv) > 2 else "slave"
    link = make_link(cfg, role=role)
    dec = p.Decoder(session=None)
    site = 1 if role == "slave" else 0

    def handler(data: bytes, recv_ns: int) -> None:
        f = dec.feed(data)
        if f is None:
            return
        if f.type == p.MsgType.PING:
            link.send(p.encode(p.pong(f, site, f.port, recv_ns, time.perf_counter_ns())))
        elif f.type == p.MsgType.SAMPLES:
            link.send(p.encode(f._replace(site=site, send_ns=time.perf_counter_ns())))

    link.set_handler(handler)
    link.open()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("ready", flush=True)
    stop.wait()
    link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
