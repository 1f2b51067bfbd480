"""Two "lab PCs" as two network namespaces joined by a veth pair (no loopback
shortcut): zenoh with mutual TLS and TCP on explicit addresses work across
them; a TCP listener left at its default (127.0.0.1) is unreachable from the
other PC. Needs root (CAP_NET_ADMIN) and `ip`; marked ``netns``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
PEER = HERE / "pong_peer.py"
PROBE = HERE / "netns_probe.py"

pytestmark = [pytest.mark.slow, pytest.mark.netns]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def lab():
    """Namespaces A (master PC, 10.77.<k>.1) and B (slave PC, 10.77.<k>.2)."""
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("network namespaces need root and iproute2")
    k = os.getpid() % 200 + 20
    a, b = f"hbA{os.getpid()}", f"hbB{os.getpid()}"
    va, vb = f"hbva{k}", f"hbvb{k}"
    made = []
    try:
        for ns in (a, b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
            made.append(ns)
        steps = [
            ("link", "add", va, "type", "veth", "peer", "name", vb),
            ("link", "set", va, "netns", a),
            ("link", "set", vb, "netns", b),
            ("-n", a, "addr", "add", f"10.77.{k}.1/24", "dev", va),
            ("-n", b, "addr", "add", f"10.77.{k}.2/24", "dev", vb),
            ("-n", a, "link", "set", va, "up"),
            ("-n", b, "link", "set", vb, "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            r = _ip(*step)
            assert r.returncode == 0, (step, r.stderr)
        yield {"a": a, "b": b, "ip_a": f"10.77.{k}.1", "ip_b": f"10.77.{k}.2"}
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # deletes the veth pair with it


def in_ns(ns: str, script: Path, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, str(script), *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def run_pair(lab, peer_cfg: dict, probe_cfg: dict, n: int = 20, wait_s: float = 20.0) -> dict:
    """Peer in B, probe in A; the probe gives up on a peer after ``wait_s``."""
    peer = in_ns(lab["b"], PEER, json.dumps(peer_cfg))
    try:
        assert peer.stdout.readline().strip() == "ready", peer.stderr.read()
        probe = in_ns(lab["a"], PROBE, json.dumps(probe_cfg), str(n), str(wait_s))
        out, err = probe.communicate(timeout=120)
        assert probe.returncode == 0, err
        return json.loads(out.strip().splitlines()[-1])
    finally:
        peer.stdin.close()
        try:
            peer.wait(20)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait(10)


def check_clock(res: dict) -> None:
    assert res["pongs"] >= 15
    # one host, one CLOCK_MONOTONIC, even across namespaces: truth 0
    assert abs(res["offset_ns"]) <= res["uncertainty_ns"]


def test_tcp_across_namespaces_on_explicit_address(lab):
    port = 7461
    res = run_pair(lab, {"kind": "tcp", "listen": f"{lab['ip_b']}:{port}"},
                   {"kind": "tcp", "connect": f"{lab['ip_b']}:{port}", "reconnect_max_s": 0.2})
    assert res["connected"] and res["echoed"] == 20
    check_clock(res)


def test_tcp_default_listener_is_not_reachable_from_the_other_pc(lab):
    port = 7462
    res = run_pair(lab, {"kind": "tcp", "listen": f":{port}"},  # host omitted: 127.0.0.1 inside B
                   {"kind": "tcp", "connect": f"{lab['ip_b']}:{port}", "reconnect_max_s": 0.2}, n=1, wait_s=3.0)
    assert res["connected"] is False and res["echoed"] == 0


def test_zenoh_mutual_tls_across_namespaces(lab, tls_certs, tmp_path):
    # the certificates generated for 127.0.0.1 do not name 10.77.x.y: make ones that do
    d = tmp_path
    ext = f"subjectAltName=IP:{lab['ip_a']},IP:{lab['ip_b']}\nextendedKeyUsage=serverAuth,clientAuth\n"
    (d / "ext").write_text(ext)
    for name in ("a", "b"):
        subprocess.run(["openssl", "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                        "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}"],
                       cwd=d, check=True, capture_output=True)
        subprocess.run(["openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", tls_certs["ca_pem"], "-CAkey",
                        tls_certs["ca_key"], "-CAcreateserial", "-out", f"{name}.pem", "-days", "2",
                        "-extfile", "ext"], cwd=d, check=True, capture_output=True)
    ep = f"tls/{lab['ip_b']}:7463"

    def cfg(name, **kw):
        return {"kind": "zenoh", "session_id": 1, "lease_ms": 500,
                "tls": {"root_ca": tls_certs["ca_pem"], "cert": str(d / f"{name}.pem"), "key": str(d / f"{name}.key")},
                **kw}

    res = run_pair(lab, cfg("b", listen=[ep]), cfg("a", connect=[ep]))
    assert res["connected"] and res["echoed"] == 20
    check_clock(res)
    # the rogue, self-signed, from the master PC: no session, nothing echoed
    rogue = {"kind": "zenoh", "session_id": 1, "connect": [ep],
             "tls": {"root_ca": tls_certs["rogue_pem"], "cert": tls_certs["rogue_pem"], "key": tls_certs["rogue_key"]}}
    res = run_pair(lab, cfg("b", listen=[ep]), rogue, n=1, wait_s=3.0)
    assert res["connected"] is False and res["echoed"] == 0
