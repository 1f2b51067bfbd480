"""The pinging site for the network-namespace test, run inside a namespace.

Run: python netns_probe.py '<link config as JSON>' N WAIT_S
Opens the link as the master, waits (up to WAIT_S) for the peer, sends N SAMPLES
frames (echoed by pong_peer.py) and N PINGs, and prints one JSON line:
{"connected": bool, "echoed": k, "pongs": m, "offset_ns": .., "uncertainty_ns": ..}.
"""

from __future__ import annotations

import json
import sys
import time

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.clock_sync import ClockOffsetEstimator
from hapbridge.bridge.net.links import make_link


def main() -> int:
    cfg = json.loads(sys.argv[1])
    n = int(sys.argv[2])
    wait_s = float(sys.argv[3])
    link = make_link(cfg, role="master")
    dec = p.Decoder(session=None)
    est = ClockOffsetEstimator()
    echoed: set[int] = set()

    def handler(data: bytes, recv_ns: int) -> None:
        f = dec.feed(data)
        if f is None:
            return
        if f.type == p.MsgType.PONG:
            est.add(*p.pong_times(f), recv_ns)
        elif f.type == p.MsgType.SAMPLES:
            echoed.add(f.seq)

    link.set_handler(handler)
    out = {"connected": False, "echoed": 0, "pongs": 0, "offset_ns": None, "uncertainty_ns": None}
    try:
        link.open()
        deadline = time.monotonic() + wait_s
        while not link.connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        out["connected"] = link.connected()
        if out["connected"]:
            for _ in range(5):  # re-send what was shed, like the tests on loopback
                for i in range(n):
                    if i not in echoed:
                        link.send(p.encode(p.Frame(p.MsgType.SAMPLES, 1, 0, 0, i, time.perf_counter_ns(), (1.0,))))
                        time.sleep(0.002)
                time.sleep(0.3)
                if len(echoed) == n:
                    break
            seq = 0
            while est.count < n and seq < 10 * n:  # a loaded host may shed a few
                link.send(p.encode(p.ping(1, 0, 0, seq, time.perf_counter_ns())))
                seq += 1
                time.sleep(0.01)
            time.sleep(0.3)
        e = est.estimate()
        out.update(echoed=len(echoed), pongs=est.count)
        if e is not None:
            out.update(offset_ns=e.offset_ns, uncertainty_ns=e.uncertainty_ns)
    finally:
        link.close()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
