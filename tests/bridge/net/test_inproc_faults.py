"""In-process link, the link contract basics, make_link validation and FaultyLink counts."""

from __future__ import annotations

import threading

import pytest

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.links import Link, faults, inproc, make_link
from hapbridge.errors import ConfigError, LinkError


def frame(seq: int) -> bytes:
    return p.encode(p.Frame(p.MsgType.SAMPLES, 1, 0, 0, seq, seq, (float(seq),)))


def seq_of(data: bytes) -> int:
    return p.decode(data).seq


def test_pair_flows_both_ways_on_a_link_thread(collector, wait_until):
    a, b = inproc.pair()
    ca, cb = collector(), collector()
    threads = set()
    a.set_handler(lambda d, t: (threads.add(threading.current_thread().name), ca(d, t)))
    b.set_handler(cb)
    assert a.send(frame(0)) is False  # not open yet: dropped and counted
    with a, b:
        assert a.connected() and b.connected()
        for i in range(100):
            assert a.send(frame(i))
            assert b.send(frame(1000 + i))
        assert wait_until(lambda: len(ca.items) == 100 and len(cb.items) == 100)
        assert [seq_of(d) for d in cb.data] == list(range(100))
        assert [seq_of(d) for d in ca.data] == [1000 + i for i in range(100)]
        assert all(isinstance(t, int) and t > 0 for _, t in ca.items)
        assert threading.current_thread().name not in threads
        assert a.stats["sent"] == 100 and a.stats["send_dropped"] == 1 and a.stats["received"] == 100
    assert not a.connected()
    a.close()  # idempotent
    with pytest.raises(LinkError):
        a.open()


def test_peer_closed_means_not_connected_and_dropped():
    a, b = inproc.pair()
    a.open()
    assert not a.connected()
    assert a.send(frame(1)) is False
    b.open()
    assert a.send(frame(2)) is True
    b.close()
    assert a.send(frame(3)) is False
    assert a.stats["send_dropped"] == 2
    a.close()


def test_full_queue_drops_instead_of_blocking(wait_until):
    a, b = inproc.pair(queue_frames=4)
    gate = threading.Event()
    b.set_handler(lambda d, t: gate.wait(10))
    with a, b:
        results = [a.send(frame(i)) for i in range(50)]
        assert results.count(False) >= 40  # 4 queued + 1 in the blocked handler at most
        assert a.stats["send_dropped"] == results.count(False)
        gate.set()


def test_handler_exception_is_counted_and_link_survives(collector, wait_until):
    a, b = inproc.pair()
    c = collector()

    def handler(d, t):
        if seq_of(d) % 2:
            raise RuntimeError("bad handler")
        c(d, t)

    b.set_handler(handler)
    with a, b:
        for i in range(10):
            a.send(frame(i))
        assert wait_until(lambda: b.stats["received"] == 10)
        assert wait_until(lambda: b.stats["handler_errors"] == 5)
        assert [seq_of(d) for d in c.data] == [0, 2, 4, 6, 8]


def test_named_inproc_links_pair_through_make_link(collector, wait_until):
    m = make_link({"kind": "inproc", "name": "t-named"}, role="master")
    s = make_link({"kind": "inproc", "name": "t-named"}, role="slave")
    assert isinstance(m, Link)
    c = collector()
    s.set_handler(c)
    with m, s:
        assert m.connected()
        assert m.send(frame(5))
        assert wait_until(lambda: c.data == [frame(5)])
        dup = make_link({"kind": "inproc", "name": "t-named"}, role="slave")
        with pytest.raises(LinkError):
            dup.open()
    # a restarted slave pairs again and counts a reconnect on the master side
    m2 = make_link({"kind": "inproc", "name": "t-named2"}, role="master").open()
    s2 = make_link({"kind": "inproc", "name": "t-named2"}, role="slave").open()
    s2.close()
    s3 = make_link({"kind": "inproc", "name": "t-named2"}, role="slave").open()
    assert m2.connected() and m2.stats["reconnects"] == 1
    s3.close()
    m2.close()


@pytest.mark.parametrize("cfg,key", [
    ({"kind": "carrier-pigeon"}, "link.kind"),
    ({"kind": "inproc", "bogus": 1}, "link.bogus"),
    ({"kind": "inproc", "session_id": -1}, "link.session_id"),
    ({"kind": "inproc", "session_id": 2**32}, "link.session_id"),
    ({"kind": "inproc", "namespace": "a/b"}, "link.namespace"),
    ({"kind": "tcp", "listen": "127.0.0.1:99999"}, "link.listen"),
    ({"kind": "tcp", "listen": ":1", "connect": ":2"}, "link.connect"),
    ({"kind": "tcp", "connect": 3.5}, "link.connect"),
    ({"kind": "tcp", "reconnect_max_s": 0}, "link.reconnect_max_s"),
    ({"kind": "zenoh", "mode": "router"}, "link.mode"),
    ({"kind": "zenoh", "mode": "client"}, "link.connect"),
    ({"kind": "zenoh", "mode": "client", "connect": ["tcp/1.2.3.4:7447"], "listen": ["tcp/127.0.0.1:1"]}, "link.listen"),
    ({"kind": "zenoh", "listen": ["127.0.0.1:7447"]}, "link.listen"),
    ({"kind": "zenoh", "lease_ms": 5}, "link.lease_ms"),
    ({"kind": "zenoh", "multicast_scouting": "yes"}, "link.multicast_scouting"),
    ({"kind": "zenoh", "tls": {"root_ca": "/nonexistent/ca.pem"}}, "link.tls.root_ca"),
    ({"kind": "inproc", "faults": {"loss": 1.5}}, "link.faults.loss"),
    ({"kind": "inproc", "faults": {"delay_s": -1}}, "link.faults.delay_s"),
    ({"kind": "inproc", "faults": {"direction": "sideways"}}, "link.faults.direction"),
    ({"kind": "inproc", "faults": {"jitter": 1}}, "link.faults.jitter"),
])
def test_make_link_names_key_value_and_rule(cfg, key):
    with pytest.raises(ConfigError) as e:
        make_link(cfg, role="master")
    assert e.value.key == key
    assert str(e.value).startswith(key)
    assert e.value.rule


def test_make_link_refuses_unknown_role():
    with pytest.raises(ConfigError) as e:
        make_link({"kind": "inproc"}, role="observer")
    assert e.value.key == "role"


def test_zenoh_tls_requires_tls_endpoints(tls_certs):
    cfg = {"kind": "zenoh", "listen": ["tcp/127.0.0.1:7999"],
           "tls": {"root_ca": tls_certs["ca_pem"], "cert": tls_certs["master_pem"], "key": tls_certs["master_key"]}}
    with pytest.raises(ConfigError) as e:
        make_link(cfg, role="master")
    assert e.value.key == "link.listen" and "tls/" in e.value.rule
    cfg["tls"] = {"root_ca": tls_certs["ca_pem"], "cert": tls_certs["master_pem"]}
    cfg["listen"] = ["tls/127.0.0.1:7999"]
    with pytest.raises(ConfigError) as e:
        make_link(cfg, role="master")
    assert e.value.key == "link.tls.key"


def run_faulty(n: int, **kw):
    a, b = inproc.pair(queue_frames=4 * n)
    fa = faults.FaultyLink(a, **kw)
    got = []
    b.set_handler(lambda d, t: got.append(seq_of(d)))
    b.open()
    fa.open()
    results = [fa.send(frame(i)) for i in range(n)]
    return fa, b, got, results


def late_seqs(seqs: list[int]) -> set[int]:
    """Distinct sequence numbers that arrived after a higher one."""
    late, top = set(), -1
    for s in seqs:
        if s < top:
            late.add(s)
        top = max(top, s)
    return late


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fault_counts_match_what_the_receiver_sees(seed, wait_until):
    n = 3000
    fa, b, got, results = run_faulty(n, loss=0.1, duplicate=0.05, reorder=0.05, seed=seed)
    fa.close()  # flushes a held frame
    f = fa.faults
    expected = n - f["lost"] + f["duplicated"]
    assert wait_until(lambda: len(got) == expected)
    b.close()
    # the injected rates are near the configured ones (binomial, > 5 sigma margins)
    assert 200 < f["lost"] < 400 and 70 < f["duplicated"] < 210 and 70 < f["reordered"] < 210
    assert results.count(False) == f["lost"] == fa.stats["send_dropped"]
    assert len(got) - len(set(got)) == f["duplicated"]
    assert len(set(got)) == n - f["lost"]
    assert len(late_seqs(got)) == f["reordered"]
    # same seed, same faults
    fa2, b2, got2, _ = run_faulty(n, loss=0.1, duplicate=0.05, reorder=0.05, seed=seed)
    fa2.close()
    assert wait_until(lambda: len(got2) == expected)
    b2.close()
    assert got2 == got


def test_fault_free_wrapper_is_transparent(wait_until):
    fa, b, got, results = run_faulty(500)
    assert all(results)
    assert wait_until(lambda: len(got) == 500)
    assert got == list(range(500))
    assert fa.faults == {"lost": 0, "duplicated": 0, "reordered": 0, "delayed": 0}
    fa.close()
    b.close()


def test_fault_delay_holds_frames_back_in_order(wait_until):
    a, b = inproc.pair()
    fa = faults.FaultyLink(a, delay_s=0.2, seed=0)
    arrivals = []
    b.set_handler(lambda d, t: arrivals.append((seq_of(d), t)))
    b.open()
    fa.open()
    sent_ns = {}
    import time

    for i in range(20):
        sent_ns[i] = time.perf_counter_ns()
        fa.send(frame(i))
    assert wait_until(lambda: len(arrivals) == 20)
    assert [s for s, _ in arrivals] == list(range(20))
    assert all(t - sent_ns[s] >= 0.2e9 for s, t in arrivals)  # never early (late is allowed)
    assert fa.faults["delayed"] == 20
    fa.close()
    b.close()


def test_faults_on_receive_side_and_from_config(wait_until):
    m = make_link({"kind": "inproc", "name": "t-rx-faults",
                   "faults": {"loss": 0.2, "seed": 7, "direction": "receive"}}, role="master")
    s = make_link({"kind": "inproc", "name": "t-rx-faults"}, role="slave")
    assert isinstance(m, faults.FaultyLink)
    got = []
    m.set_handler(lambda d, t: got.append(seq_of(d)))
    with m, s:
        assert all(s.send(frame(i)) for i in range(1000))  # the slave's own sends are clean
        assert wait_until(lambda: len(got) == 1000 - m.faults_received["lost"])
        assert 100 < m.faults_received["lost"] < 300
        assert m.faults["lost"] == 0
        assert m.stats["fault_rx_lost"] == m.faults_received["lost"]
        assert m.send(frame(1)) and m.connected()
