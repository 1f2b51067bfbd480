"""Link latency and clock-offset benchmark (two OS processes on loopback).

One-way latency of 52-byte frames sent at 1 kHz, measured side by side in one
run for four variants:

* ``hapbridge_zenoh``: :class:`ZenohLink` on both ends, frames built with
  :func:`protocol.encode` and checked with :class:`protocol.Decoder`;
* ``bare_zenoh``: the shortest zenoh-python publisher/subscriber pair with the
  same QoS (REAL_TIME, express, DROP) and the same 52 bytes;
* ``hapbridge_tcp``: :class:`TcpLink` on both ends, encode/decode as above;
* ``bare_tcp``: a plain TCP_NODELAY socket pair, fixed 52-byte records.

Latency = receiver's ``perf_counter_ns()`` once it holds the decoded frame
minus the sender's ``perf_counter_ns()`` just before sending; both processes
read the same CLOCK_MONOTONIC, so no clock correction enters. During the
hapbridge runs the sender also pings (every 50 ms) and the receiver answers
with PONGs: the clock-offset estimate's error is its distance from the true
offset 0.

Targets: zenoh overhead (hapbridge - bare median) <= 50 us, TCP median
<= 2x bare, clock-offset error <= 100 us.

Run: ``python -m bench.run link`` (or ``--quick``); the receiver side is
``python -m bench.bench_link --receiver VARIANT ADDRESS N``.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.clock_sync import ClockOffsetEstimator
from hapbridge.bridge.net.links import make_link

SESSION = 0xB0B0
PERIOD_NS = 1_000_000
WARMUP = 200
PING_EVERY = 50
VARIANTS = ("hapbridge_zenoh", "bare_zenoh", "hapbridge_tcp", "bare_tcp")
KEY = "bench/link/bare"
RECORD = struct.Struct("<qI40x")  # bare: send_ns, seq, padding to 52 bytes like a 3-value frame


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bare_zenoh_config(listen: list[str], connect: list[str]):
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def _link_cfg(variant: str, address: str, side: str) -> dict:
    if variant == "hapbridge_zenoh":
        key = "listen" if side == "receiver" else "connect"
        return {"kind": "zenoh", "namespace": "bench", "session_id": SESSION, key: [address]}
    key = "listen" if side == "receiver" else "connect"
    return {"kind": "tcp", key: address}


# --- receiver process ------------------------------------------------------------


def receiver(variant: str, address: str, n: int) -> int:
    """Receive ``n`` measured frames (after WARMUP), print latency stats as JSON."""
    lat = np.zeros(n, dtype=np.int64)
    got = [0]
    done = threading.Event()
    now = time.perf_counter_ns

    def record(seq: int, send_ns: int, t: int) -> None:
        i = seq - WARMUP
        if 0 <= i < n:
            lat[i] = t - send_ns
            got[0] += 1
            if got[0] == n:
                done.set()

    cleanup = []
    if variant.startswith("hapbridge"):
        link = make_link(_link_cfg(variant, address, "receiver"), role="slave")
        dec = p.Decoder(session=SESSION)

        def handler(data: bytes, recv_ns: int) -> None:
            f = dec.feed(data)
            if f is None:
                return
            if f.type == p.MsgType.SAMPLES:
                record(f.seq, f.send_ns, now())
            elif f.type == p.MsgType.PING:
                link.send(p.encode(p.pong(f, 1, 0, recv_ns, now())))

        link.set_handler(handler)
        link.open()
        cleanup.append(link.close)
    elif variant == "bare_zenoh":
        import zenoh

        session = zenoh.open(_bare_zenoh_config([address], []))

        def on_sample(sample) -> None:
            send_ns, seq = RECORD.unpack(sample.payload.to_bytes())
            record(seq, send_ns, now())

        sub = session.declare_subscriber(KEY, on_sample)
        cleanup += [session.close, sub.undeclare]
    else:
        host, port = address.rsplit(":", 1)
        srv = socket.socket()
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, int(port)))
        srv.listen(1)

        def serve() -> None:
            conn, _ = srv.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf = b""
            size = RECORD.size
            while not done.is_set():
                chunk = conn.recv(65536)
                if not chunk:
                    return
                buf += chunk
                while len(buf) >= size:
                    send_ns, seq = RECORD.unpack_from(buf, 0)
                    buf = buf[size:]
                    record(seq, send_ns, now())  # like the others: once the values are unpacked
            conn.close()

        threading.Thread(target=serve, daemon=True).start()
        cleanup.append(srv.close)
    print("ready", flush=True)
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    done.wait()
    out = {"received": int(got[0]), "expected": n, "lat_ns": lat[lat > 0].tolist()}
    print(json.dumps(out), flush=True)
    for fn in reversed(cleanup):
        fn()
    return 0


# --- sender (this process) -------------------------------------------------------


def _pace(i: int, t0: int) -> None:
    """Sleep until period ``i`` (absolute deadlines; lateness does not bias the
    measurement, the send time is taken after the wait)."""
    delay = (t0 + i * PERIOD_NS - time.perf_counter_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


def run_variant(variant: str, n: int) -> dict:
    port = _free_port()
    address = f"tcp/127.0.0.1:{port}" if "zenoh" in variant else f"127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "bench.bench_link", "--receiver", variant, address, str(n)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"{variant}: receiver did not start")
        result = _send(variant, address, n)
        proc.stdin.close()
        line = proc.stdout.readline()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    result.update(json.loads(line))
    return result


def _send(variant: str, address: str, n: int) -> dict:
    total = WARMUP + n
    extra: dict = {}
    now = time.perf_counter_ns
    payload = (0.1, -2.0, 0.05)
    if variant.startswith("hapbridge"):
        link = make_link(_link_cfg(variant, address, "sender"), role="master")
        est = ClockOffsetEstimator(window=32, best=8)
        dec = p.Decoder(session=SESSION)

        def handler(data: bytes, recv_ns: int) -> None:
            f = dec.feed(data)
            if f is not None and f.type == p.MsgType.PONG:
                est.add(*p.pong_times(f), recv_ns)

        link.set_handler(handler)
        link.open()
        deadline = time.monotonic() + 20
        while not link.connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not link.connected():
            link.close()
            raise RuntimeError(f"{variant}: no peer")
        time.sleep(0.2)
        encode, Frame, SAMPLES = p.encode, p.Frame, p.MsgType.SAMPLES
        dropped = 0
        t0 = now()
        for i in range(total):
            _pace(i, t0)
            if i % PING_EVERY == 0:
                link.send(p.encode(p.ping(SESSION, 0, 0, i, now())))
            ok = link.send(encode(Frame(SAMPLES, SESSION, 0, 0, i, now(), payload)))
            dropped += not ok
        time.sleep(0.3)
        e = est.estimate()
        link.close()
        extra = {"send_dropped": dropped}
        if e is not None:
            extra["clock"] = {"offset_ns": e.offset_ns, "uncertainty_ns": e.uncertainty_ns, "rtt_ns": e.rtt_ns,
                              "pongs": e.count, "error_us": abs(e.offset_ns) / 1e3}
    elif variant == "bare_zenoh":
        import zenoh

        session = zenoh.open(_bare_zenoh_config([], [address]))
        pub = session.declare_publisher(KEY, priority=zenoh.Priority.REAL_TIME, express=True,
                                        congestion_control=zenoh.CongestionControl.DROP)
        deadline = time.monotonic() + 20
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        pack = RECORD.pack
        t0 = now()
        for i in range(total):
            _pace(i, t0)
            pub.put(pack(now(), i))
        time.sleep(0.3)
        pub.undeclare()
        session.close()
    else:
        host, port = address.rsplit(":", 1)
        sock = socket.create_connection((host, int(port)), timeout=10)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pack = RECORD.pack
        t0 = now()
        for i in range(total):
            _pace(i, t0)
            sock.sendall(pack(now(), i))
        time.sleep(0.3)
        sock.close()
    return extra


def _stats(lat_ns: list[int]) -> dict:
    if not lat_ns:
        return {"median_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    us = np.asarray(lat_ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p90_us": float(np.percentile(us, 90)),
            "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()), "min_us": float(us.min())}


def run(quick: bool) -> dict:
    """Interleaved rounds (the variant order rotates each round) so that load
    from other processes hits every variant alike."""
    rounds, per_round = (2, 250) if quick else (5, 1000)
    load_before = os.getloadavg()
    lat: dict[str, list[int]] = {v: [] for v in VARIANTS}
    received = {v: 0 for v in VARIANTS}
    dropped = {v: 0 for v in VARIANTS}
    clocks: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for r in range(rounds):
        order = VARIANTS[r % len(VARIANTS):] + VARIANTS[:r % len(VARIANTS)]
        for variant in order:
            res = run_variant(variant, per_round)
            lat[variant] += res["lat_ns"]
            received[variant] += res["received"]
            dropped[variant] += res.get("send_dropped", 0)
            if "clock" in res:
                clocks[variant].append(res["clock"])
        print(f"   round {r + 1}/{rounds}: " + ", ".join(
            f"{v} {np.median(lat[v]) / 1e3:.0f} us" for v in VARIANTS if lat[v]), flush=True)
    results = {}
    for v in VARIANTS:
        results[v] = {"frames": rounds * per_round, "received": received[v], "send_dropped": dropped[v], **_stats(lat[v])}
        if clocks[v]:
            errs = [c["error_us"] for c in clocks[v]]
            results[v]["clock"] = {"runs": clocks[v], "error_us_max": max(errs),
                                   "error_us_median": float(np.median(errs))}
        print(f"   {v:16s} median {results[v]['median_us']:7.1f} us  p99 {results[v]['p99_us']:8.1f} us"
              f"  max {results[v]['max_us']:8.1f} us  received {received[v]}/{rounds * per_round}", flush=True)
    hz, bz = results["hapbridge_zenoh"], results["bare_zenoh"]
    ht, bt = results["hapbridge_tcp"], results["bare_tcp"]
    zenoh_overhead = hz["median_us"] - bz["median_us"]
    tcp_ratio = ht["median_us"] / bt["median_us"]
    clock_err = max(results[v]["clock"]["error_us_max"] for v in ("hapbridge_zenoh", "hapbridge_tcp"))
    summary = {
        "frames_per_variant": rounds * per_round,
        "rounds": rounds,
        "frame_bytes": 52,
        "rate_hz": 1e9 / PERIOD_NS,
        "zenoh_overhead_median_us": zenoh_overhead,
        "zenoh_overhead_p99_us": hz["p99_us"] - bz["p99_us"],
        "zenoh_overhead_target_us": 50.0,
        "zenoh_overhead_ok": zenoh_overhead <= 50.0,
        "tcp_median_ratio": tcp_ratio,
        "tcp_ratio_target": 2.0,
        "tcp_ratio_ok": tcp_ratio <= 2.0,
        "clock_offset_error_us_max": clock_err,
        "clock_offset_error_target_us": 100.0,
        "clock_offset_ok": clock_err <= 100.0,
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
    }
    print(f"   zenoh overhead {zenoh_overhead:+.1f} us (target <= 50), TCP ratio {tcp_ratio:.2f} (target <= 2),"
          f" clock-offset error max {clock_err:.1f} us (target <= 100); load average {load_before[0]:.1f} ->"
          f" {summary['load_average_after'][0]:.1f} on {os.cpu_count()} CPUs", flush=True)
    return {"summary": summary, "variants": results}


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--receiver":
        sys.exit(receiver(sys.argv[2], sys.argv[3], int(sys.argv[4])))
    print(__doc__)
    sys.exit(2)
