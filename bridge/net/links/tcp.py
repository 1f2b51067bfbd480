"""TCP link: length-prefixed frames over one TCP connection with TCP_NODELAY.

Stream format: each frame is preceded by its length as a little-endian u16
(1..``max_frame_bytes``, default :data:`hapbridge.bridge.net.protocol.MAX_FRAME_SIZE`).
A zero or oversized length means the stream is out of step: the connection is
reset and counted (``stats["bad_length"]``), never a crash; bytes left
unfinished when the peer goes away are counted in ``stats["partial"]``.

One side listens (``listen="127.0.0.1:7450"``; a bare ``":7450"`` or
``"7450"`` binds 127.0.0.1: loopback unless you name another address), the
other connects (``connect="host:port"``) and reconnects with exponential
back-off (50 ms doubling up to ``reconnect_max_s``).

Handshake (:meth:`~hapbridge.bridge.net.links.base.Link.set_handshake`): the
connecting side sends its HELLO first; the listener holds every new connection
as *pending* -- nothing is sent to it -- until its first frame passes the
site's check (a HELLO of the right session, channel and key) within
``handshake_timeout_s``; a connection that stays silent, sends something else,
or exceeds the pending limit is closed and counted (``handshake_timeout``,
``handshake_failed``, ``handshake_refused``). An identified connection becomes
the peer only when there is none, or when the current one has been silent for
``replace_after_s`` (a restarted peer replaces its dead connection; a stray
client never displaces a live one: ``handshake_busy``). The listener then
answers with its own HELLO, and the connecting side in turn treats its
connection as up only once that answer passed the check.

A reader thread per connection delivers frames; ``send`` writes from the
caller's thread with ``MSG_DONTWAIT``: a frame that does not fit in the socket
buffer is dropped (``send`` returns False) instead of blocking the loop; a
frame accepted in part is finished before the next one (so the stream never
tears).

Example::

    srv = TcpLink("master", listen="127.0.0.1:0").open()
    cli = TcpLink("slave", connect=f"127.0.0.1:{srv.address[1]}").open()
"""

from __future__ import annotations

import selectors
import socket
import struct
import threading
import time

from hapbridge.bridge.net import protocol
from hapbridge.bridge.net.links.base import Link
from hapbridge.errors import ConfigError, LinkError

LENGTH = struct.Struct("<H")
DEFAULT_PORT = 7450
DEFAULT_HOST = "127.0.0.1"
_INITIAL_BACKOFF_S = 0.05
MAX_PENDING = 16
"""Connections at most waiting for their handshake at once; more are closed at once."""


def parse_address(key: str, value) -> tuple[str, int]:
    """``"host:port"`` / ``":port"`` / ``"port"`` / ``"[v6]:port"`` -> (host, port).

    A missing host is 127.0.0.1 (loopback by default). Raises ConfigError.
    """
    if isinstance(value, int) and not isinstance(value, bool):
        host, port_s = DEFAULT_HOST, str(value)
    elif isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            end = text.find("]")
            if end < 0 or text[end + 1:end + 2] != ":":
                raise ConfigError(key, value, "must be 'host:port' (IPv6 as '[addr]:port')")
            host, port_s = text[1:end], text[end + 2:]
        elif ":" in text:
            host, _, port_s = text.rpartition(":")
        else:
            host, port_s = "", text
        host = host or DEFAULT_HOST
    else:
        raise ConfigError(key, value, "must be a 'host:port' string")
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ConfigError(key, value, "port must be an integer 0..65535")
    return host, int(port_s)


class _Pending:
    """A connection waiting for its first frame."""

    __slots__ = ("sock", "buf", "deadline")

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self.sock = sock
        self.buf = bytearray()
        self.deadline = deadline


class TcpLink(Link):
    """A TCP link end.

    Parameters
    ----------
    role : str
    listen : str, optional
        Address to listen on (exactly one of ``listen``/``connect``).
    connect : str, optional
        Address to connect to.
    reconnect_max_s : float
        Largest back-off between connection attempts (s).
    max_frame_bytes : int
        Largest accepted frame; a longer length prefix resets the connection.
    handshake_timeout_s : float
        How long a new connection may take to identify itself.
    replace_after_s : float
        An identified new connection replaces the current peer only when that
        has been silent this long.
    """

    kind = "tcp"

    def __init__(self, role: str = "master", *, listen: str | None = None, connect: str | None = None,
                 reconnect_max_s: float = 2.0, max_frame_bytes: int = protocol.MAX_FRAME_SIZE,
                 handshake_timeout_s: float = 1.0, replace_after_s: float = 0.5) -> None:
        super().__init__(role)
        if (listen is None) == (connect is None):
            raise ConfigError("link.listen", listen, "give exactly one of listen / connect for a TCP link")
        self.listen_addr = parse_address("link.listen", listen) if listen is not None else None
        self.connect_addr = parse_address("link.connect", connect) if connect is not None else None
        if not reconnect_max_s > 0:
            raise ConfigError("link.reconnect_max_s", reconnect_max_s, "must be > 0")
        if not 1 <= max_frame_bytes <= 0xFFFF:
            raise ConfigError("link.max_frame_bytes", max_frame_bytes, "must be 1..65535")
        self.reconnect_max_s = float(reconnect_max_s)
        self.max_frame_bytes = int(max_frame_bytes)
        self.handshake_timeout_s = float(handshake_timeout_s)
        self.replace_after_s = float(replace_after_s)
        self._counters.update({"bad_length": 0, "partial": 0, "connects": 0, "send_errors": 0,
                               "handshake_timeout": 0, "handshake_failed": 0, "handshake_refused": 0,
                               "handshake_busy": 0})
        self._server: socket.socket | None = None
        self._bound: tuple[str, int] | None = None
        self._sock: socket.socket | None = None
        self._identified = False  # connecting side: the listener's HELLO passed the check
        self._last_rx_ns = 0
        self._send_lock = threading.Lock()
        self._pending = b""
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._readers: list[threading.Thread] = []
        self._conn_cv = threading.Condition()

    @property
    def address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a listening link (after open)."""
        return self._bound

    # --- lifecycle ------------------------------------------------------------

    def _open(self) -> None:
        if self.listen_addr is not None:
            host, port = self.listen_addr
            family = socket.AF_INET6 if ":" in host else socket.AF_INET
            srv = socket.socket(family, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                srv.bind((host, port))
                srv.listen(16)
            except OSError as exc:
                srv.close()
                raise LinkError(f"tcp link: cannot listen on {host}:{port} ({exc.strerror or exc})") from None
            srv.setblocking(False)
            self._server = srv
            self._bound = srv.getsockname()[:2]
            target = self._accept_loop
        else:
            target = self._connect_loop
        t = threading.Thread(target=target, name=f"tcp-{self.role}", daemon=True)
        self._threads.append(t)
        t.start()

    def _close(self) -> None:
        self._stop.set()
        with self._conn_cv:
            self._conn_cv.notify_all()
        if self._server is not None:  # first, so a peer cannot reconnect meanwhile
            self._shutdown(self._server)
        self._drop_connection(None)
        for t in self._threads + self._readers:
            if t is not threading.current_thread():
                t.join(timeout=5.0)

    # --- connection management -----------------------------------------------

    @staticmethod
    def _tune(sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        sock.settimeout(None)

    def _adopt(self, sock: socket.socket, leftover: bytes = b"", *, identified: bool = True) -> None:
        self._tune(sock)
        with self._send_lock:  # the lock _close's drop takes: a connection adopted after it is closed here
            closing = self._stop.is_set()
            if not closing:
                # count first: whoever sees connected() also sees the counters
                if self._counters["connects"] > 0:
                    self._count("reconnects")
                self._count("connects")
                old = self._sock
                self._sock = sock
                self._pending = b""
                self._identified = identified
                self._last_rx_ns = time.perf_counter_ns()
        if closing:  # accepted or connected while the link closed: never left open for the peer
            self._shutdown(sock)
            return
        if old is not None:
            self._shutdown(old)
        reader = threading.Thread(target=self._read_loop, args=(sock, bytearray(leftover)),
                                  name=f"tcp-read-{self.role}", daemon=True)
        self._readers = [r for r in self._readers if r.is_alive()] + [reader]
        reader.start()

    @staticmethod
    def _shutdown(sock: socket.socket) -> None:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            sock.close()
        except OSError:
            pass

    def _drop_connection(self, sock: socket.socket | None) -> None:
        """Forget ``sock`` (or the current socket if None) and wake the connector."""
        with self._send_lock:
            cur = self._sock
            if sock is None or cur is sock:
                self._sock = None
                self._pending = b""
                self._identified = False
            else:
                cur = None
        target = sock if sock is not None else cur
        if target is not None:
            self._shutdown(target)
        with self._conn_cv:
            self._conn_cv.notify_all()

    def _first_frame(self, buf: bytearray) -> tuple[bytes | None, bool]:
        """(the first length-prefixed frame of ``buf`` or None, whether ``buf`` is broken)."""
        if len(buf) < LENGTH.size:
            return None, False
        (n,) = LENGTH.unpack_from(buf, 0)
        if n == 0 or n > self.max_frame_bytes:
            return None, True
        if len(buf) < LENGTH.size + n:
            return None, False
        return bytes(buf[LENGTH.size:LENGTH.size + n]), False

    def _accept_loop(self) -> None:
        srv = self._server
        sel = selectors.DefaultSelector()
        try:
            sel.register(srv, selectors.EVENT_READ, None)
        except (ValueError, OSError):  # closed before this thread ran: nothing to accept
            sel.close()
            return
        pending: dict[socket.socket, _Pending] = {}

        def close_pending(p: _Pending, counter: str) -> None:
            sel.unregister(p.sock)
            del pending[p.sock]
            self._shutdown(p.sock)
            self._count(counter)

        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.05):
                    if key.data is None:
                        try:
                            sock, _ = srv.accept()
                        except (BlockingIOError, InterruptedError):
                            continue
                        except OSError:
                            if self._stop.is_set():
                                return
                            continue
                        if self._check is None:  # no handshake configured: the old behaviour
                            self._adopt(sock)
                            continue
                        if len(pending) >= MAX_PENDING:
                            self._shutdown(sock)
                            self._count("handshake_refused")
                            continue
                        sock.setblocking(False)
                        p = _Pending(sock, time.monotonic() + self.handshake_timeout_s)
                        pending[sock] = p
                        sel.register(sock, selectors.EVENT_READ, p)
                        continue
                    p = key.data
                    try:
                        chunk = p.sock.recv(4096)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        chunk = b""
                    if not chunk:
                        close_pending(p, "handshake_failed")
                        continue
                    p.buf += chunk
                    frame, broken = self._first_frame(p.buf)
                    if broken:
                        close_pending(p, "handshake_failed")
                    elif frame is not None:
                        sel.unregister(p.sock)
                        del pending[p.sock]
                        self._handshake_done(p, frame)
                now = time.monotonic()
                for p in [p for p in pending.values() if now > p.deadline]:
                    close_pending(p, "handshake_timeout")
        finally:
            for p in list(pending.values()):
                self._shutdown(p.sock)
            sel.close()

    def _handshake_done(self, p: _Pending, frame: bytes) -> None:
        """A pending connection sent its first frame: adopt it, or close it and count why."""
        if not self._check(frame):
            self._shutdown(p.sock)
            self._count("handshake_failed")
            return
        cur = self._sock
        silent_s = (time.perf_counter_ns() - self._last_rx_ns) * 1e-9
        if cur is not None and silent_s < self.replace_after_s:
            self._shutdown(p.sock)
            self._count("handshake_busy")  # a live peer is not displaced
            return
        sock = p.sock
        sock.setblocking(True)
        if self._hello is not None:
            try:
                msg = self._hello()
                sock.sendall(LENGTH.pack(len(msg)) + msg)
            except OSError:
                self._shutdown(sock)
                self._count("handshake_failed")
                return
        self._adopt(sock, leftover=bytes(p.buf))

    def _connect_loop(self) -> None:
        backoff = _INITIAL_BACKOFF_S
        host, port = self.connect_addr
        while not self._stop.is_set():
            if self._sock is not None:
                with self._conn_cv:
                    self._conn_cv.wait_for(lambda: self._sock is None or self._stop.is_set(), timeout=1.0)
                backoff = _INITIAL_BACKOFF_S
                continue
            try:
                sock = socket.create_connection((host, port), timeout=1.0)
                if self._hello is not None:
                    msg = self._hello()
                    sock.sendall(LENGTH.pack(len(msg)) + msg)
            except OSError:
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.reconnect_max_s)
                continue
            if self._stop.is_set():
                self._shutdown(sock)
                return
            self._adopt(sock, identified=self._check is None)

    def _read_loop(self, sock: socket.socket, buf: bytearray) -> None:
        maxlen = self.max_frame_bytes
        unpack = LENGTH.unpack_from
        hdr = LENGTH.size
        recv = sock.recv
        first = True
        while True:
            if buf and first:
                chunk = b""  # the bytes that came with the handshake are handled first
            else:
                try:
                    chunk = recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    if buf:
                        self._count("partial")
                    self._drop_connection(sock)
                    return
            first = False
            recv_ns = time.perf_counter_ns()
            self._last_rx_ns = recv_ns
            if not buf and len(chunk) > hdr and self._identified:
                # fast path: the chunk is exactly one whole frame (the usual case at 1 kHz)
                (n,) = unpack(chunk, 0)
                if n == len(chunk) - hdr and n <= maxlen:
                    self._deliver(chunk[hdr:], recv_ns)
                    continue
            buf += chunk
            pos = 0
            size = len(buf)
            while size - pos >= hdr:
                (n,) = unpack(buf, pos)
                if n == 0 or n > maxlen:
                    self._count("bad_length")
                    self._drop_connection(sock)
                    return
                if size - pos - hdr < n:
                    break
                start = pos + hdr
                frame = bytes(buf[start:start + n])
                if not self._identified:
                    # connecting side: the listener's first frame must identify it
                    if self._check is not None and not self._check(frame):
                        self._count("handshake_failed")
                        self._drop_connection(sock)
                        return
                    self._identified = True
                self._deliver(frame, recv_ns)
                pos = start + n
            if pos:
                del buf[:pos]

    # --- data -----------------------------------------------------------------

    def _send(self, data: bytes) -> bool:
        n = len(data)
        if not 0 < n <= self.max_frame_bytes:
            return False
        with self._send_lock:
            sock = self._sock
            if sock is None or not self._identified:
                return False  # nothing goes to a socket whose peer has not identified itself
            try:
                if self._pending:
                    k = sock.send(self._pending, socket.MSG_DONTWAIT)
                    self._pending = self._pending[k:]
                    if self._pending:
                        return False
                msg = LENGTH.pack(n) + data
                k = sock.send(msg, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return False
            except OSError:
                self._count("send_errors")
                broken = sock
            else:
                if k < len(msg):
                    self._pending = msg[k:]
                return True
        self._drop_connection(broken)
        return False

    def connected(self) -> bool:
        return self._sock is not None and self._identified


def from_config(t, role: str) -> TcpLink:
    """Build from a validated ``[link]`` :class:`~hapbridge.validate.Table`.

    With neither ``listen`` nor ``connect`` the master listens and the slave
    connects, both on 127.0.0.1:7450.
    """
    listen = t.raw("listen", None)
    connect = t.raw("connect", None)
    if listen is not None and connect is not None:
        raise ConfigError(t.key("connect"), connect, "give either listen or connect for a TCP link, not both")
    if listen is None and connect is None:
        if role == "master":
            listen = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
        else:
            connect = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
    if listen is not None:
        parse_address(t.key("listen"), listen)
    else:
        parse_address(t.key("connect"), connect)
    return TcpLink(role, listen=listen, connect=connect,
                   reconnect_max_s=t.number("reconnect_max_s", 2.0, positive=True, le=60.0),
                   max_frame_bytes=t.integer("max_frame_bytes", protocol.MAX_FRAME_SIZE, minimum=protocol.MIN_FRAME_SIZE,
                                             maximum=0xFFFF),
                   handshake_timeout_s=t.number("handshake_timeout_s", 1.0, positive=True, le=30.0),
                   replace_after_s=t.number("replace_after_s", 0.5, positive=True, le=60.0))
