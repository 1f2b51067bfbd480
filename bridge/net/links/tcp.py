"""TCP link: length-prefixed frames over one TCP connection with TCP_NODELAY.

Stream format: each frame is preceded by its length as a little-endian u16
(1..``max_frame_bytes``, default :data:`hapbridge.bridge.net.protocol.MAX_FRAME_SIZE`).
A zero or oversized length means the stream is out of step: the connection is
reset and counted (``stats["bad_length"]``), never a crash; bytes left
unfinished when the peer goes away are counted in ``stats["partial"]``.

One side listens (``listen="127.0.0.1:7450"``; a bare ``":7450"`` or
``"7450"`` binds 127.0.0.1: loopback unless you name another address), the
other connects (``connect="host:port"``). Every attempt that does not end in a
lasting connection -- refused, unreachable, refused at the handshake, closed
within :data:`STABLE_S` -- waits an exponential back-off before the next
(50 ms doubling up to ``reconnect_max_s``); only a connection that was
identified and lasted starts again from 50 ms. :meth:`TcpLink.diagnosis` says
what was tried last and how it went.

Handshake (:meth:`~hapbridge.bridge.net.links.base.Link.set_handshake`): the
connecting side sends its HELLO first; the listener holds every new connection
as *pending* -- nothing is sent to it -- until its first frame passes the
site's check (a HELLO of the right session, role, channel, ports and key)
within ``handshake_timeout_s``; a connection that stays silent, sends
something else, or exceeds the pending limit is closed and counted
(``handshake_timeout``, ``handshake_failed``, ``handshake_refused``). An
identified connection becomes the peer only when there is none, or when the
current one has been silent for ``replace_after_s`` (a restarted peer replaces
its dead connection; a stray client never displaces a live one:
``handshake_busy``). The listener then answers with its own HELLO, naming the
incarnation it accepted, and the connecting side in turn treats its connection
as up only once that answer passed the check. A connection refused after a
HELLO (of any version, with any key) is told the listener's HELLO before it is
closed, so the refused side names the difference too (two masters, another
session, the master paired with another slave) and backs off; anything else
gets nothing.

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
STABLE_S = 1.0
"""A connection identified and up this long was a real peer: the next attempt after it
ends is made at once (any shorter-lived one backs off)."""
ANSWER_TIMEOUT_S = 0.2
"""How long the listener tries to tell a refused connection its HELLO."""
MAX_PENDING = 16
"""Connections at most waiting for their handshake at once; more are closed at once."""


def _outcome_of(exc: OSError) -> tuple[str, str]:
    """(kind, detail) of a failed connect: refused, timeout, unresolved, unreachable or error."""
    import errno

    if isinstance(exc, ConnectionRefusedError):
        return "refused", "connection refused"
    if isinstance(exc, (TimeoutError, socket.timeout)):
        return "timeout", "no answer within 1 s"
    if isinstance(exc, socket.gaierror):
        return "unresolved", f"the host name does not resolve ({exc.strerror or exc})"
    if exc.errno in (errno.EHOSTUNREACH, errno.ENETUNREACH, errno.EADDRNOTAVAIL):
        return "unreachable", exc.strerror or str(exc)
    return "error", exc.strerror or str(exc)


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
        self._peer_where: str | None = None  # the current connection's remote address
        self._ident_ns: int | None = None  # when the current connection was identified
        self._attempts = 0
        self._backoff_s = 0.0
        self._outcome: tuple[int, str, str, str] | None = None  # (t_ns, kind, detail, origin): the newest
        self._incoming = 0  # connections the listener accepted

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
                self._ident_ns = self._last_rx_ns if identified else None
                self._peer_where = self._origin(sock)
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
    def _origin(sock: socket.socket) -> str:
        """``host:port`` of the remote end of ``sock`` (``?`` once it is gone)."""
        try:
            host, port = sock.getpeername()[:2]
        except OSError:
            return "?"
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def _note(self, kind: str, detail: str = "", origin: str = "") -> None:
        """Keep what the newest attempt or connection came to (for :meth:`diagnosis`)."""
        self._outcome = (time.perf_counter_ns(), kind, detail, origin)

    def where(self) -> str:
        if self.connect_addr is not None:
            host, port = self.connect_addr
            return f"{host}:{port}"
        return self._peer_where if self._sock is not None and self._peer_where else self._listen_text()

    def _listen_text(self) -> str:
        host, port = self._bound or self.listen_addr
        return f"{host}:{port}"

    def diagnosis(self) -> dict:
        """``kind``, ``connected``; ``side`` (``connect`` or ``listen``), ``endpoint``,
        ``attempts`` (connects tried) or ``incoming`` (connections accepted), ``outcome``,
        ``detail`` and ``origin`` of the newest attempt or connection, ``since_ns`` (when;
        perf_counter ns), ``retry_s`` (the current back-off of the connecting side)."""
        d = super().diagnosis()
        out = self._outcome
        d.update(side="connect" if self.connect_addr is not None else "listen",
                 endpoint=self.where() if self.connect_addr is not None else self._listen_text(),
                 attempts=self._attempts, incoming=self._incoming, retry_s=self._backoff_s,
                 outcome=out[1] if out else None, detail=out[2] if out else "", origin=out[3] if out else "",
                 since_ns=out[0] if out else None)
        return d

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
                        self._incoming += 1
                        if self._check is None:  # no handshake configured: the old behaviour
                            self._adopt(sock)
                            continue
                        if len(pending) >= MAX_PENDING:
                            self._shutdown(sock)
                            self._count("handshake_refused")
                            self._note("pending_limit", f"more than {MAX_PENDING} connections waiting at once")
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
                        self._note("closed", "closed before it sent a HELLO", self._origin(p.sock))
                        close_pending(p, "handshake_failed")
                        continue
                    p.buf += chunk
                    frame, broken = self._first_frame(p.buf)
                    if broken:
                        self._note("not_hapbridge", "sent bytes that are not hapbridge frames", self._origin(p.sock))
                        close_pending(p, "handshake_failed")
                    elif frame is not None:
                        sel.unregister(p.sock)
                        del pending[p.sock]
                        self._handshake_done(p, frame)
                now = time.monotonic()
                for p in [p for p in pending.values() if now > p.deadline]:
                    self._note("silent", f"sent nothing within {self.handshake_timeout_s:g} s", self._origin(p.sock))
                    close_pending(p, "handshake_timeout")
        finally:
            for p in list(pending.values()):
                self._shutdown(p.sock)
            sel.close()

    def _handshake_done(self, p: _Pending, frame: bytes) -> None:
        """A pending connection sent its first frame: adopt it, or tell it this site's HELLO,
        close it and count why (a live peer is never displaced: ``busy``)."""
        origin = self._origin(p.sock)
        silent_s = (time.perf_counter_ns() - self._last_rx_ns) * 1e-9
        busy = self._sock is not None and silent_s < self.replace_after_s
        why = self._check(frame, origin, busy=busy)
        if why is not None:
            self._count("handshake_busy" if why == "busy" else "handshake_failed")
            self._note("handshake", why, origin)
            if frame[:2] == protocol.MAGIC and len(frame) > 3 and frame[3] == protocol.MsgType.HELLO \
                    and self._hello is not None:  # a site said HELLO (any version, any key): tell it ours,
                self._answer(p.sock, self._hello())  # so that it can name the difference from its side too
            self._shutdown(p.sock)
            return
        sock = p.sock
        sock.setblocking(True)
        if self._hello is not None:
            try:
                msg = self._hello(protocol.peek_boot(frame))
                sock.sendall(LENGTH.pack(len(msg)) + msg)
            except OSError:
                self._shutdown(sock)
                self._count("handshake_failed")
                return
        self._note("adopted", "", origin)
        self._adopt(sock, leftover=bytes(p.buf))

    @staticmethod
    def _answer(sock: socket.socket, msg: bytes) -> None:
        """Best effort: one frame to a connection about to be closed (never waits long)."""
        try:
            sock.settimeout(ANSWER_TIMEOUT_S)
            sock.sendall(LENGTH.pack(len(msg)) + msg)
        except OSError:
            pass

    def _connect_loop(self) -> None:
        backoff = _INITIAL_BACKOFF_S
        host, port = self.connect_addr
        while not self._stop.is_set():
            self._attempts += 1
            sock = None
            try:
                sock = socket.create_connection((host, port), timeout=1.0)
                if self._hello is not None:
                    msg = self._hello()
                    sock.sendall(LENGTH.pack(len(msg)) + msg)
            except OSError as exc:
                if sock is not None:
                    self._shutdown(sock)
                self._note(*_outcome_of(exc), origin=self.where())
                backoff = self._back_off(backoff)
                continue
            if self._stop.is_set():
                self._shutdown(sock)
                return
            self._adopt(sock, identified=self._check is None)
            with self._conn_cv:  # until this connection ends
                while self._sock is sock and not self._stop.is_set():
                    self._conn_cv.wait(1.0)
            ident = self._ident_ns
            if ident is not None and (time.perf_counter_ns() - ident) * 1e-9 >= STABLE_S:
                backoff = _INITIAL_BACKOFF_S  # it was a real peer: try again at once
                self._backoff_s = 0.0
                continue
            backoff = self._back_off(backoff)

    def _back_off(self, backoff: float) -> float:
        """Wait ``backoff`` (unless the link closes) and return the next, doubled up to the ceiling."""
        self._backoff_s = backoff
        self._stop.wait(backoff)
        return min(backoff * 2, self.reconnect_max_s)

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
                    if not self._identified:
                        self._note("closed", "the listener closed the connection without an answer", self.where())
                    elif self._peer_where:
                        self._note("lost", "the connection ended", self._peer_where)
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
                    if not self._identified:
                        self._note("not_hapbridge", "answers with bytes that are not hapbridge frames", self.where())
                    self._drop_connection(sock)
                    return
                if size - pos - hdr < n:
                    break
                start = pos + hdr
                frame = bytes(buf[start:start + n])
                if not self._identified:
                    # connecting side: the listener's first frame must identify it
                    why = self._check(frame, self.where(), answer=True) if self._check is not None else None
                    if why is not None:
                        self._count("handshake_busy" if why in ("busy", "paired") else "handshake_failed")
                        self._note("handshake", why, self.where())
                        self._drop_connection(sock)
                        return
                    self._identified = True
                    self._ident_ns = recv_ns
                    self._note("adopted", "", self.where())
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
