"""TCP link on real loopback sockets: both directions, loopback default, reconnects,
bad length prefixes, a peer that stops reading, and a peer in another process."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hapbridge.bridge.net import protocol as p
from hapbridge.bridge.net.links import make_link
from hapbridge.bridge.net.links.tcp import TcpLink

PEER = Path(__file__).with_name("pong_peer.py")


def frame(seq: int, n: int = 3) -> bytes:
    return p.encode(p.Frame(p.MsgType.SAMPLES, 7, 0, 0, seq, seq, (float(seq),) * n))


def seqs(items) -> list[int]:
    return [p.decode(d).seq for d, _ in items]


@pytest.fixture
def server():
    links = []

    def make(**cfg):
        link = make_link({"kind": "tcp", "listen": ":0", **cfg}, role="master")
        links.append(link)
        return link

    yield make
    for link in links:
        link.close()


def connect_to(srv, **cfg):
    return make_link({"kind": "tcp", "connect": f"127.0.0.1:{srv.address[1]}", "reconnect_max_s": 0.2, **cfg},
                     role="slave")


def test_listener_binds_loopback_by_default(server):
    assert make_link({"kind": "tcp"}, role="master").listen_addr == ("127.0.0.1", 7450)
    assert make_link({"kind": "tcp"}, role="slave").connect_addr == ("127.0.0.1", 7450)
    srv = server().open()
    host, port = srv._server.getsockname()[:2]
    assert host == "127.0.0.1" and port > 0 and srv.address == (host, port)


def test_frames_flow_both_ways_with_nodelay(server, collector, wait_until):
    srv = server()
    cs, cc = collector(), collector()
    srv.set_handler(cs)
    srv.open()
    cli = connect_to(srv)
    cli.set_handler(cc)
    with cli:
        assert wait_until(lambda: cli.connected() and srv.connected())
        assert cli._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        assert srv._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        for i in range(500):
            assert cli.send(frame(i))
            assert srv.send(frame(10_000 + i))
        assert wait_until(lambda: len(cs.items) == 500 and len(cc.items) == 500)
        assert seqs(cs.items) == list(range(500))
        assert seqs(cc.items) == [10_000 + i for i in range(500)]
        assert cli.stats["sent"] == 500 and srv.stats["received"] == 500
        assert srv.send(b"x" * 70_000) is False  # larger than a frame may be
    assert wait_until(lambda: not srv.connected())


def test_client_reconnects_after_listener_restarts(server, collector, wait_until):
    srv = server()
    srv.open()
    port = srv.address[1]
    cli = connect_to(srv)
    with cli:
        assert wait_until(cli.connected)
        srv.close()
        assert wait_until(lambda: not cli.connected())
        assert cli.send(frame(1)) is False  # no peer: dropped, never blocked
        time.sleep(0.5)  # several failed attempts with back-off
        c = collector()
        srv2 = make_link({"kind": "tcp", "listen": f"127.0.0.1:{port}"}, role="master")
        srv2.set_handler(c)
        with srv2:
            assert wait_until(cli.connected)
            assert cli.stats["reconnects"] == 1
            assert wait_until(lambda: cli.send(frame(2)) and len(c.items) > 0)
            assert 2 in seqs(c.items)


def test_listener_takes_a_restarted_client(server, collector, wait_until):
    c = collector()
    srv = server()
    srv.set_handler(c)
    srv.open()
    cli = connect_to(srv).open()
    assert wait_until(srv.connected)
    cli.close()
    assert wait_until(lambda: not srv.connected())
    cli2 = connect_to(srv).open()
    # both ends see the connection on their own threads: wait for each
    assert wait_until(srv.connected) and wait_until(cli2.connected)
    assert srv.stats["reconnects"] == 1
    assert cli2.send(frame(9))
    assert wait_until(lambda: seqs(c.items) == [9])
    cli2.close()


def raw_client(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    return s


def peer_closed(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except (ConnectionResetError, TimeoutError):
        return True


@pytest.mark.parametrize("prefix", [struct.pack("<H", 0), struct.pack("<H", 0xFFFF), struct.pack("<H", p.MAX_FRAME_SIZE + 1)])
def test_bad_length_prefix_resets_and_counts(server, collector, wait_until, prefix):
    c = collector()
    srv = server()
    srv.set_handler(c)
    srv.open()
    s = raw_client(srv.address[1])
    s.sendall(struct.pack("<H", len(frame(1))) + frame(1) + prefix + b"\x01" * 40)
    assert peer_closed(s)
    s.close()
    assert wait_until(lambda: srv.stats["bad_length"] == 1)
    assert seqs(c.items) == [1]  # the good frame before it still arrived
    cli = connect_to(srv).open()  # the listener is still serving
    assert wait_until(cli.connected)
    assert cli.send(frame(2))
    assert wait_until(lambda: len(c.items) == 2) and seqs(c.items) == [1, 2]
    cli.close()


def test_partial_frame_at_disconnect_is_counted(server, collector, wait_until):
    c = collector()
    srv = server()
    srv.set_handler(c)
    srv.open()
    s = raw_client(srv.address[1])
    s.sendall(struct.pack("<H", len(frame(1))) + frame(1)[:20])
    s.close()
    assert wait_until(lambda: srv.stats["partial"] == 1)
    assert c.items == []
    assert wait_until(lambda: not srv.connected())


def test_send_never_blocks_and_never_tears_the_stream(wait_until):
    """A peer that stops reading: sends are dropped (False) instead of blocking, and
    what did go out is a sequence of whole frames."""
    lsock = socket.socket()
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 65536)  # fixed (no autotuning), inherited by accept()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    cli = TcpLink("slave", connect=f"127.0.0.1:{lsock.getsockname()[1]}")
    cli.open()
    conn, _ = lsock.accept()
    assert wait_until(cli.connected)
    frames = [p.encode(p.Frame(p.MsgType.SAMPLES, 7, 0, 0, i, i, (1.0,) * p.MAX_VALUES)) for i in range(50_000)]
    t0 = time.perf_counter()
    results = []
    for data in frames:
        results.append(cli.send(data))
    elapsed = time.perf_counter() - t0
    assert results.count(False) > 0, "the socket buffers (<= 4 MB + 64 KB) cannot hold 14 MB"
    assert elapsed < 10.0  # it did not block (a blocking send would hang forever here)
    assert cli.stats["sent"] == results.count(True)
    # now the peer reads again: the next accepted send first finishes any frame
    # left half-written, so the stream stays whole
    buf = bytearray()
    conn.settimeout(5)

    def drain():
        while True:
            chunk = conn.recv(1 << 20)
            if not chunk:
                return
            buf.extend(chunk)

    reader = threading.Thread(target=drain)
    reader.start()
    last = p.encode(p.Frame(p.MsgType.SAMPLES, 7, 0, 0, 50_000, 0, (1.0,) * p.MAX_VALUES))
    assert wait_until(lambda: cli.send(last))
    sent = cli.stats["sent"]
    time.sleep(0.2)
    cli.close()
    reader.join(10)
    conn.close()
    lsock.close()
    # parse: whole frames only, in order, exactly the ones send() accepted
    pos, got = 0, []
    while pos < len(buf):
        (n,) = struct.unpack_from("<H", buf, pos)
        assert n == p.HEADER_SIZE + 8 * p.MAX_VALUES + p.CRC_SIZE  # a whole untagged frame of 32 values
        got.append(p.decode(bytes(buf[pos + 2:pos + 2 + n])).seq)
        pos += 2 + n
    assert pos == len(buf)
    assert len(got) == sent
    assert got == sorted(got) and got[-1] == 50_000


def test_reconnect_after_peer_process_is_killed(server, collector, wait_until):
    c = collector()
    srv = server()
    srv.set_handler(c)
    srv.open()
    cfg = json.dumps({"kind": "tcp", "connect": f"127.0.0.1:{srv.address[1]}", "reconnect_max_s": 0.2})

    def start():
        proc = subprocess.Popen([sys.executable, str(PEER), cfg], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        return proc

    proc = start()
    try:
        assert wait_until(srv.connected)
        assert srv.send(frame(1))
        assert wait_until(lambda: 1 in seqs(c.items))  # echoed back by the peer process
        proc.kill()
        proc.wait(10)
        assert wait_until(lambda: not srv.connected())
        proc = start()
        assert wait_until(srv.connected)
        assert srv.stats["reconnects"] == 1
        assert wait_until(lambda: srv.send(frame(2)) and 2 in seqs(c.items))
    finally:
        proc.kill()
        proc.wait(10)


@pytest.mark.parametrize("seed", [1, 2])
def test_stream_split_at_random_points_reassembles_exactly(server, collector, wait_until, seed):
    """Frames written in random pieces (with pauses so the reader sees them as
    separate chunks) arrive whole, in order, each exactly once."""
    import random

    rng = random.Random(seed)
    c = collector()
    srv = server()
    srv.set_handler(c)
    srv.open()
    frames = [p.encode(p.Frame(p.MsgType.SAMPLES, 7, 0, 0, i, i, tuple(rng.uniform(-1, 1) for _ in range(rng.randrange(33)))))
              for i in range(300)]
    stream = b"".join(struct.pack("<H", len(f)) + f for f in frames)
    s = raw_client(srv.address[1])
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    pos = 0
    while pos < len(stream):
        k = rng.choice([1, 2, 3, rng.randrange(1, 300), rng.randrange(1, 2000)])
        s.sendall(stream[pos:pos + k])
        pos += k
        if rng.random() < 0.2:
            time.sleep(0.001)
    assert wait_until(lambda: len(c.items) == 300)
    assert c.data == frames
    assert srv.stats["bad_length"] == 0 and srv.stats["partial"] == 0
    s.close()


# --- the handshake: peers identify themselves before anything flows -----------------------


HELLO_BODY = p.Hello(p.ROLE_BITS["master"], 1, 1, 1, 1, 0.0)


def _hello(boot: int):
    def hello(peer_boot=None):
        return p.encode(p.Frame(p.MsgType.HELLO, 7, 0, 0, 0, 1, HELLO_BODY, boot=boot, peer_boot=peer_boot or 0))
    return hello


def _is_hello(data: bytes, origin: str = "", *, answer: bool = False, busy: bool = False) -> str | None:
    """The sites' check, reduced: a HELLO of session 7 passes unless the link is busy."""
    try:
        ok = p.decode(data, session=7).type is p.MsgType.HELLO
    except Exception:  # noqa: BLE001
        ok = False
    return "busy" if ok and busy else None if ok else "hello"


def _identified(link, boot, check=_is_hello):
    link.set_handshake(_hello(boot), check)
    return link


def test_a_silent_stray_gets_nothing_and_is_closed_after_the_handshake_timeout(server, collector, wait_until):
    srv = _identified(server(handshake_timeout_s=0.3), 1)
    srv.set_handler(collector())
    srv.open()
    stray = raw_client(srv.address[1])
    stray.settimeout(2.0)
    t0 = time.monotonic()
    assert srv.send(frame(1)) is False  # no identified peer: nothing goes anywhere
    assert stray.recv(65536) == b""  # closed without a byte
    assert 0.25 < time.monotonic() - t0 < 1.5
    assert wait_until(lambda: srv.stats["handshake_timeout"] == 1) and not srv.connected()


def test_a_peer_is_adopted_after_its_hello_and_a_second_one_does_not_displace_it(server, collector, wait_until):
    got = collector()
    srv = _identified(server(), 1)
    srv.set_handler(got)
    srv.open()
    a_got = collector()
    a = _identified(connect_to(srv), 2)
    a.set_handler(a_got)
    a.open()
    assert wait_until(lambda: srv.connected() and a.connected())
    answer = p.decode(a_got.data[0], session=7)  # the listener answered with its own HELLO, naming a's boot
    assert answer.type is p.MsgType.HELLO and answer.boot == 1 and answer.peer_boot == 2
    b = _identified(connect_to(srv), 3)
    b.open()
    stop = threading.Event()

    def stream():  # the live peer keeps talking
        i = 100
        while not stop.is_set():
            a.send(frame(i))
            i += 1
            time.sleep(0.001)

    th = threading.Thread(target=stream)
    th.start()
    try:
        assert wait_until(lambda: srv.stats["handshake_busy"] >= 1)  # b was identified, then refused
        time.sleep(0.2)
        assert srv.stats["reconnects"] == 0 and a.connected()
        n = len(got.items)
        assert wait_until(lambda: len(got.items) > n + 20)  # a's frames keep arriving
    finally:
        stop.set()
        th.join()
        b.close()  # first: it keeps retrying, and would be adopted once a is gone
        a.close()
    # the first peer gone: a new one is adopted
    c = _identified(connect_to(srv), 4)
    c.open()
    try:
        # adopted, and its frames are the ones that arrive (a HELLO b sent before it closed may
        # still be adopted first on a loaded machine, then dropped: one reconnect more)
        assert wait_until(lambda: c.connected() and srv.connected() and srv.stats["reconnects"] >= 1)
        assert wait_until(lambda: (c.send(frame(4242)), frame(4242) in got.data)[1])
        assert srv.stats["reconnects"] <= 2
    finally:
        c.close()


def test_a_first_frame_that_is_not_a_hello_closes_the_connection(server, collector, wait_until):
    srv = _identified(server(), 1)
    srv.set_handler(got := collector())
    srv.open()
    s = raw_client(srv.address[1])
    s.sendall(struct.pack("<H", len(frame(1))) + frame(1))  # samples, no HELLO
    s.settimeout(2.0)
    assert s.recv(65536) == b""
    assert wait_until(lambda: srv.stats["handshake_failed"] == 1) and got.items == []


def test_a_refused_connection_is_told_why_and_backs_off(server, wait_until):
    """A connection the listener refuses gets the listener's HELLO (so the refused side can
    name the difference) and is closed; the connecting side then waits a doubling back-off
    up to reconnect_max_s instead of reconnecting at once (the storm: ~1300 a second)."""
    srv = _identified(server(), 1, check=lambda data, origin="", **kw: "role")  # refuses everyone
    srv.open()
    told = []

    def check(data, origin="", *, answer=False, busy=False):
        told.append((p.decode(data, session=7), answer))
        return "role"

    cli = _identified(connect_to(srv, reconnect_max_s=0.4), 2, check=check)
    cli.open()
    try:
        assert wait_until(lambda: srv.stats["handshake_failed"] >= 1)
        time.sleep(2.0)
        n = srv.stats["handshake_failed"]
        d = cli.diagnosis()
    finally:
        cli.close()
    # 50 + 100 + 200 ms, then every 400 ms: about 6 attempts in 2 s; a busy machine makes fewer
    assert 2 <= n <= 9, n
    assert told and all(f.type is p.MsgType.HELLO and f.boot == 1 and answer for f, answer in told)
    assert d["side"] == "connect" and d["outcome"] == "handshake" and d["detail"] == "role"
    assert d["retry_s"] == 0.4 and d["attempts"] >= n
    assert cli.stats["connects"] == n and not cli.connected()


def test_a_refused_connect_backs_off_and_says_so(free_port):
    """Nothing listens: every attempt is refused, attempts follow the back-off, and the link
    says what it tried and how it went."""
    port = free_port()
    cli = make_link({"kind": "tcp", "connect": f"127.0.0.1:{port}", "reconnect_max_s": 0.4}, role="slave")
    cli.open()
    try:
        time.sleep(1.5)
        d = cli.diagnosis()
    finally:
        cli.close()
    assert d["outcome"] == "refused" and d["endpoint"] == f"127.0.0.1:{port}"
    assert 2 <= d["attempts"] <= 7, d  # 0, 50, 150, 350, 750, 1150 ms ...
    assert cli.where() == f"127.0.0.1:{port}"
