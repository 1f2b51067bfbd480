"""Clock-offset estimation: synthetic exchanges with a known offset and asymmetric
jitter, invariants, and a real link to another process (truth 0 on one host)."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.clock_sync import ClockOffsetEstimator, exchange_offset, to_local_ns
from hapbridge.bridge.net.links import make_link

PEER = Path(__file__).with_name("pong_peer.py")


def synthetic(rng, theta_ns, n, *, base_out=80_000, base_back=20_000, jitter_out=300_000, jitter_back=40_000,
              turnaround=5_000, period=250_000_000):
    """Exchanges with peer clock = local + theta; one-way delays are a fixed
    asymmetric part plus exponential (asymmetric) queueing."""
    t = 10**12
    for _ in range(n):
        d_out = base_out + int(rng.expovariate(1 / jitter_out))
        d_back = base_back + int(rng.expovariate(1 / jitter_back))
        t1 = t
        t2 = t1 + d_out + theta_ns
        t3 = t2 + turnaround + rng.randrange(20_000)
        t4 = t3 - theta_ns + d_back
        yield t1, t2, t3, t4
        t += period


@pytest.mark.parametrize("theta_ns", [0, 1, -7_654_321, 123_456_789_012, -(10**11)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_known_offset_within_uncertainty(theta_ns, seed):
    rng = random.Random(seed)
    est = ClockOffsetEstimator(window=32, best=8)
    assert est.estimate() is None and est.to_local_ns(5) is None
    for k, q in enumerate(synthetic(rng, theta_ns, 200)):
        assert est.add(*q)
        e = est.estimate()
        assert abs(e.offset_ns - theta_ns) <= e.uncertainty_ns, (k, e)
        assert e.consistent
        assert e.rtt_ns >= 100_000  # never below the fixed part of the path
    e = est.estimate()
    assert e.count == 32 and e.used == 8
    # the bias of a single exchange is (d_out - d_back)/2 >= 30 us here; the
    # min-RTT window does much better than a naive average
    naive = sum(exchange_offset(*q)[0] for q in synthetic(random.Random(seed), theta_ns, 200)) / 200 - theta_ns
    assert abs(e.offset_ns - theta_ns) < abs(naive)
    assert e.uncertainty_ns <= e.rtt_ns // 2 + 1
    local = est.to_local_ns(theta_ns + 5_000_000_000)
    assert abs(local - 5_000_000_000) <= e.uncertainty_ns
    assert to_local_ns(100, 30) == 70


@settings(max_examples=200, deadline=None)
@given(theta=st.integers(-(10**15), 10**15), seed=st.integers(0, 10**6), n=st.integers(1, 64),
       best=st.integers(1, 16))
def test_truth_always_inside_bounds_without_drift(theta, seed, n, best):
    est = ClockOffsetEstimator(window=16, best=best)
    for q in synthetic(random.Random(seed), theta, n):
        est.add(*q)
    e = est.estimate()
    assert e.consistent
    assert e.offset_ns - e.uncertainty_ns <= theta <= e.offset_ns + e.uncertainty_ns


def test_impossible_exchanges_are_refused_and_counted():
    est = ClockOffsetEstimator(max_rtt_ns=10_000_000)
    assert not est.add(100, 50, 40, 200)  # t3 < t2
    assert not est.add(100, 150, 160, 90)  # t4 < t1
    assert not est.add(0, 10, 1_000_000, 20)  # negative round trip
    assert not est.add(0, 10, 20, 50_000_000)  # rtt above the bound
    assert est.rejected == 4 and est.count == 0 and est.estimate() is None
    with pytest.raises(ValueError):
        ClockOffsetEstimator(window=4, best=5)


def test_clock_step_is_flagged_inconsistent_and_widened():
    rng = random.Random(5)
    est = ClockOffsetEstimator(window=16, best=16)
    for q in synthetic(rng, 0, 8):
        est.add(*q)
    before = est.estimate()
    for q in synthetic(rng, 2_000_000, 8):  # the peer clock jumps by 2 ms
        est.add(*q)
    e = est.estimate()
    assert before.consistent and not e.consistent
    assert e.uncertainty_ns > 1_000_000  # the disagreement is reported, not hidden
    est.reset()
    for q in synthetic(rng, 2_000_000, 8):
        est.add(*q)
    e = est.estimate()
    assert e.consistent and abs(e.offset_ns - 2_000_000) <= e.uncertainty_ns


@pytest.mark.parametrize("kind", ["tcp", "zenoh"])
def test_offset_over_a_real_link_to_another_process_is_zero(kind, free_port, wait_until):
    """Both processes read CLOCK_MONOTONIC (perf_counter_ns): the true offset is 0."""
    port = free_port()
    if kind == "tcp":
        mine = {"kind": "tcp", "listen": f"127.0.0.1:{port}"}
        theirs = {"kind": "tcp", "connect": f"127.0.0.1:{port}", "reconnect_max_s": 0.2}
    else:
        mine = {"kind": "zenoh", "listen": [f"tcp/127.0.0.1:{port}"], "session_id": 11}
        theirs = {"kind": "zenoh", "connect": [f"tcp/127.0.0.1:{port}"], "session_id": 11}
    link = make_link(mine, role="master")
    est = ClockOffsetEstimator(window=32, best=8)
    dec = p.Decoder(session=0x5EED)

    def handler(data, recv_ns):
        f = dec.feed(data)
        if f is not None and f.type == p.MsgType.PONG:
            est.add(*p.pong_times(f), recv_ns)

    link.set_handler(handler)
    link.open()
    proc = subprocess.Popen([sys.executable, str(PEER), json.dumps(theirs)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert wait_until(link.connected)
        seq = 0
        deadline = time.monotonic() + 30
        # a loaded host may drop a few, and delay all of a window's exchanges by more than 10 ms:
        # the estimate narrows with the next quiet moment of the link (its window is the last 32)
        while (est.count < 30 or est.uncertainty_ns >= 5_000_000) and time.monotonic() < deadline:
            link.send(p.encode(p.ping(0x5EED, 0, 0, seq, time.perf_counter_ns())))
            seq += 1
            time.sleep(0.01)
        assert est.count >= 30
        e = est.estimate()
        assert abs(e.offset_ns) <= e.uncertainty_ns, e
        assert e.uncertainty_ns < 5_000_000, e  # loopback: far below a haptic period budget
        assert dec.counts["accepted"] >= 30 and dec.rejected == 0
    finally:
        proc.stdin.close()
        proc.wait(15)
        link.close()
    assert proc.returncode == 0
