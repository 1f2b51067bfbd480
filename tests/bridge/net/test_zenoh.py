"""zenoh link with real sessions on 127.0.0.1: explicit endpoints, multicast scouting
off, unique ports. Peer mode both ways, presence via liveliness, isolation by
session id, a `hapbridge router` process with two client-mode sites, mutual TLS."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.links import make_link
from hapbridge.bridge.net.links.zenoh_link import build_config

PEER = Path(__file__).with_name("pong_peer.py")


def frame(seq: int, session: int = 3) -> bytes:
    return p.encode(p.Frame(p.MsgType.SAMPLES, session, 0, 0, seq, seq, (float(seq), -1.0)))


def seqs(items) -> list[int]:
    return [p.decode(d).seq for d, _ in items]


def peer_pair(port: int, **extra):
    ep = f"tcp/127.0.0.1:{port}"
    m = make_link({"kind": "zenoh", "session_id": 3, "listen": [ep], **extra}, role="master")
    s = make_link({"kind": "zenoh", "session_id": 3, "connect": [ep], **extra}, role="slave")
    return m, s


def test_config_is_explicit_and_lease_short():
    cfg = build_config(mode="peer", listen=["tcp/127.0.0.1:1"], connect=[], lease_ms=500)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 500
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]
    link = make_link({"kind": "zenoh", "namespace": "lab7", "session_id": 0xAB}, role="slave")
    assert link.tx_key == "hapbridge/lab7/000000ab/s2m" and link.rx_key == "hapbridge/lab7/000000ab/m2s"
    assert link.connect == ["tcp/127.0.0.1:7448"] and link.listen == []


def test_peer_frames_both_ways_and_presence(free_port, collector, wait_until, deliver_all):
    m, s = peer_pair(free_port())
    cm, cs = collector(), collector()
    m.set_handler(cm)
    s.set_handler(cs)
    s.open()  # the connecting side first: it opens without a peer and retries
    assert not s.connected()
    assert s.send(frame(0)) is False
    m.open()
    try:
        import zenoh

        assert m._pub.priority == zenoh.Priority.REAL_TIME
        assert m._pub.congestion_control == zenoh.CongestionControl.DROP
        assert wait_until(lambda: m.connected() and s.connected())
        assert not deliver_all(m, {i: frame(i) for i in range(200)}, lambda: seqs(cs.items))
        assert not deliver_all(s, {i: frame(i) for i in range(1000, 1200)}, lambda: seqs(cm.items))
        assert set(seqs(cs.items)) == set(range(200))
        assert set(seqs(cm.items)) == set(range(1000, 1200))
        assert all(t > 0 for _, t in cm.items)
        assert m.stats["peer_appeared"] == 1
        s.close()
        assert wait_until(lambda: not m.connected())  # liveliness DELETE on a clean close
        assert m.stats["peer_lost"] == 1
        assert m.send(frame(5)) is False
    finally:
        s.close()
        m.close()


def test_other_session_id_gets_nothing(free_port, collector, wait_until, deliver_all):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    m = make_link({"kind": "zenoh", "session_id": 3, "listen": [ep]}, role="master")
    s_ok = make_link({"kind": "zenoh", "session_id": 3, "connect": [ep]}, role="slave")
    s_other = make_link({"kind": "zenoh", "session_id": 4, "connect": [ep]}, role="slave")
    c_ok, c_other = collector(), collector()
    s_ok.set_handler(c_ok)
    s_other.set_handler(c_other)
    with m, s_ok, s_other:
        assert wait_until(lambda: m.connected() and s_ok.connected())
        assert wait_until(lambda: len(s_other.peers()) > 0)  # it is connected, just another session
        assert not s_other.connected()
        assert not deliver_all(m, {i: frame(i) for i in range(20)}, lambda: seqs(c_ok.items))
        assert c_other.items == []


def test_killed_peer_process_is_noticed(free_port, collector, wait_until):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    m = make_link({"kind": "zenoh", "session_id": 3, "listen": [ep]}, role="master")
    c = collector()
    m.set_handler(c)
    m.open()
    cfg = json.dumps({"kind": "zenoh", "session_id": 3, "connect": [ep]})
    proc = subprocess.Popen([sys.executable, str(PEER), cfg], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert wait_until(m.connected)
        assert wait_until(lambda: m.send(frame(42)) and 42 in seqs(c.items))  # echoed by the other process
        proc.kill()
        proc.wait(10)
        assert wait_until(lambda: not m.connected())
        assert m.stats["peer_lost"] == 1
    finally:
        proc.kill()
        proc.wait(10)
        m.close()


def test_frozen_peer_is_noticed_after_the_short_lease(free_port, wait_until):
    """SIGSTOP: the peer's socket stays open, only the lease can tell. With
    lease_ms = 500 it must be noticed long before zenoh's default 10 s lease."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    m = make_link({"kind": "zenoh", "session_id": 3, "listen": [ep], "lease_ms": 500}, role="master").open()
    cfg = json.dumps({"kind": "zenoh", "session_id": 3, "connect": [ep], "lease_ms": 500})
    proc = subprocess.Popen([sys.executable, str(PEER), cfg], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert wait_until(m.connected)
        proc.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        assert wait_until(lambda: not m.connected())
        noticed_s = time.monotonic() - t0
        assert noticed_s < 5.0, noticed_s  # 10x the lease; the default lease would take ~10 s
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait(10)
        m.close()


def test_router_command_with_two_client_sites(free_port, collector, wait_until, deliver_all):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "hapbridge.cli", "router", "--listen", ep],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = router.stdout.readline()
        assert "listening on" in line and ep in line, line
        cfg = {"kind": "zenoh", "mode": "client", "connect": [ep], "session_id": 3}
        m, s = make_link(cfg, role="master"), make_link(cfg, role="slave")
        cm, cs = collector(), collector()
        m.set_handler(cm)
        s.set_handler(cs)
        with m, s:
            assert wait_until(lambda: m.connected() and s.connected())
            assert not deliver_all(m, {i: frame(i) for i in range(50)}, lambda: seqs(cs.items))
            assert not deliver_all(s, {i: frame(i) for i in range(500, 550)}, lambda: seqs(cm.items))
            assert set(seqs(cs.items)) == set(range(50))
            assert set(seqs(cm.items)) == set(range(500, 550))
        router.send_signal(signal.SIGTERM)
        assert router.wait(15) == 0
    finally:
        router.kill()
        router.wait(10)


def test_router_stops_on_sigint_with_exit_0(free_port):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "hapbridge.cli", "router", "--listen", ep],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert ep in router.stdout.readline()
        router.send_signal(signal.SIGINT)
        assert router.wait(15) == 0
        assert "Traceback" not in router.stderr.read()
    finally:
        router.kill()
        router.wait(10)


def test_client_without_router_fails_at_once(free_port):
    from hapbridge.errors import LinkError

    link = make_link({"kind": "zenoh", "mode": "client", "connect": [f"tcp/127.0.0.1:{free_port()}"]}, role="master")
    with pytest.raises(LinkError):
        link.open()
    link.close()


def test_router_refuses_bad_flags_with_exit_2():
    r = subprocess.run([sys.executable, "-m", "hapbridge.cli", "router", "--listen", "nonsense"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "router.listen" in r.stderr and "Traceback" not in r.stderr


def tls_cfg(certs, name: str, ca: str = "ca_pem", **kw) -> dict:
    return {"kind": "zenoh", "session_id": 3,
            "tls": {"root_ca": certs[ca], "cert": certs[f"{name}_pem"], "key": certs[f"{name}_key"]}, **kw}


def test_mutual_tls_end_to_end_and_rogue_gets_nothing(tls_certs, free_port, collector, wait_until, deliver_all):
    ep = f"tls/127.0.0.1:{free_port()}"
    m = make_link(tls_cfg(tls_certs, "master", listen=[ep]), role="master")
    s = make_link(tls_cfg(tls_certs, "slave", connect=[ep]), role="slave")
    # a rogue with a self-signed certificate (trusting itself), and one with no certificate
    rogue = make_link(tls_cfg(tls_certs, "rogue", ca="rogue_pem", connect=[ep]), role="slave")
    nocert = make_link({"kind": "zenoh", "session_id": 3, "connect": [ep],
                        "tls": {"root_ca": tls_certs["ca_pem"], "mutual": False}}, role="slave")
    # a rogue with a self-signed certificate that does trust the real CA
    rogue_ca = make_link(tls_cfg(tls_certs, "rogue", connect=[ep]), role="slave")
    cs, cr, cn, crc, cm = collector(), collector(), collector(), collector(), collector()
    s.set_handler(cs)
    rogue.set_handler(cr)
    nocert.set_handler(cn)
    rogue_ca.set_handler(crc)
    m.set_handler(cm)
    with m, s, rogue, nocert, rogue_ca:
        assert wait_until(lambda: m.connected() and s.connected())
        assert not deliver_all(m, {i: frame(i) for i in range(30)}, lambda: seqs(cs.items))
        assert not deliver_all(s, {99: frame(99)}, lambda: seqs(cm.items))
        # give the intruders every chance (zenoh retries connecting), then look
        time.sleep(1.0)
        assert not deliver_all(m, {i: frame(i) for i in range(30, 60)}, lambda: seqs(cs.items))
        assert set(seqs(cs.items)) == set(range(60)) and set(seqs(cm.items)) == {99}
        assert cr.items == [] and cn.items == [] and crc.items == []
        assert rogue.peers() == [] and nocert.peers() == [] and rogue_ca.peers() == []
        assert not rogue.connected() and not nocert.connected() and not rogue_ca.connected()
        assert len(m.peers()) == 1  # only the real slave got in
