"""The one link interface between two sites.

A :class:`Link` moves opaque frames (``bytes``, see
:mod:`hapbridge.bridge.net.protocol`) to the peer site and hands every received
frame to a handler on a link thread. Concrete links: ``inproc`` (tests, one
process), ``tcp`` (length-prefixed frames over one TCP connection) and
``zenoh`` (default; pub/sub with liveliness). ``faults.FaultyLink`` wraps any
of them.

Contract (every link, checked by ``tests/bridge/net/``: test_tcp.py, test_zenoh.py, test_inproc_faults.py)::

    link.set_handler(fn)   # fn(data: bytes, recv_ns: int); called on a link
                           # thread; must return quickly (hand the frame on)
    link.set_handshake(hello, check)  # optional: a connection-oriented link sends
                           # hello() first and adopts a peer only once its first
                           # frame passes check(frame, origin, answer=, busy=) (TCP);
                           # others ignore it
    link.where()           # the peer's address, for messages ("127.0.0.1:7450")
    link.diagnosis()       # what the link last tried and how it went (a dict), for
                           # "why is there no peer"
    link.open()            # may raise LinkError; returns without a peer
    ok = link.send(data)   # never blocks for long; False = dropped (counted)
    link.connected()       # a peer is present now
    link.stats             # dict: sent, send_dropped, received, reconnects,
                           # handler_errors, plus link-specific counters
    link.close()           # idempotent; joins the link's threads

``recv_ns`` is ``time.perf_counter_ns()`` taken as soon as the bytes reached
Python (CLOCK_MONOTONIC on Linux). Links are context managers.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from hapbridge.errors import LinkError

Handler = Callable[[bytes, int], None]


def _no_handler(data: bytes, recv_ns: int) -> None:
    """Default handler: frames arriving before ``set_handler`` are discarded
    (and still counted as ``received``)."""


class Link:
    """Base class: state, counters and handler dispatch.

    Subclasses implement ``_open``, ``_close``, ``_send(data) -> bool`` and
    ``connected``; they call :meth:`_deliver` for every received frame.
    """

    kind = "base"

    def __init__(self, role: str = "master") -> None:
        self.role = role
        self._handler: Handler = _no_handler
        self._state = "new"  # new -> open -> closed
        self._state_lock = threading.Lock()
        self._count_lock = threading.Lock()  # counters are bumped from several threads
        self._counters: dict[str, int] = {
            "sent": 0, "send_dropped": 0, "received": 0, "reconnects": 0, "handler_errors": 0,
        }

    # --- public API ---------------------------------------------------------

    def set_handler(self, fn: Handler) -> None:
        """Set the receive callback ``fn(data: bytes, recv_ns: int)``.

        It runs on a link thread and must not block (push into a bounded
        buffer and return). An exception in it is counted in
        ``stats["handler_errors"]`` and never stops the link.
        """
        if not callable(fn):
            raise TypeError(f"handler must be callable, got {fn!r}")
        self._handler = fn

    def set_handshake(self, hello: Callable[..., bytes], check: Callable[..., str | None]) -> None:
        """Identify peers before anything flows.

        ``hello(peer_boot=None)`` is this end's HELLO: the first frame on a new
        connection, the listener's answer (naming the incarnation it accepts as
        ``peer_boot``) and what a refused connection is told before it is closed, so
        that it can name the difference from its side too.
        ``check(frame, origin, answer=False, busy=False)`` judges a peer's first frame:
        None accepts it, otherwise the reason it is refused (``"busy"`` when the link
        has a live peer, see the link). Links without connections (zenoh, in-process)
        keep nothing of it; the site judges every HELLO itself and waits for the
        pairing before it sends samples."""
        self._hello, self._check = hello, check

    _hello: Callable[..., bytes] | None = None
    _check: Callable[..., str | None] | None = None

    def where(self) -> str:
        """The peer's address as a user would name it (for messages)."""
        return f"the {self.kind} link"

    def diagnosis(self) -> dict:
        """What the link knows about why there is (or is not) a peer: at least
        ``kind`` and ``connected``; each link adds what it tried and how it went."""
        return {"kind": self.kind, "connected": bool(self._state == "open" and self.connected())}

    def open(self) -> "Link":
        """Open the link (bind/connect/declare). Raises LinkError on failure."""
        with self._state_lock:
            if self._state == "open":
                return self
            if self._state == "closed":
                raise LinkError(f"{self.kind} link: cannot reopen a closed link")
            self._open()
            self._state = "open"
        return self

    def send(self, data: bytes) -> bool:
        """Send one frame; False (and ``send_dropped`` += 1) if it was dropped."""
        if self._state != "open":
            self._count("send_dropped")
            return False
        try:
            ok = self._send(data)
        except Exception:  # noqa: BLE001 - a send must never raise into the loop
            ok = False
        with self._count_lock:
            self._counters["sent" if ok else "send_dropped"] += 1
        return ok

    def connected(self) -> bool:
        """True while a peer is present."""
        raise NotImplementedError

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    @property
    def stats(self) -> dict:
        """A snapshot of the counters (a new dict)."""
        with self._count_lock:
            d = dict(self._counters)
        d["connected"] = bool(self._state == "open" and self.connected())
        return d

    def close(self) -> None:
        """Close the link and join its threads; safe to call twice."""
        with self._state_lock:
            if self._state == "closed":
                return
            was_open = self._state == "open"
            self._state = "closed"
        if was_open:
            self._close()

    def __enter__(self) -> "Link":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            if getattr(self, "_state", "closed") == "open":
                self.close()
        except Exception:  # noqa: BLE001
            pass

    # --- for subclasses -----------------------------------------------------

    def _deliver(self, data: bytes, recv_ns: int | None = None) -> None:
        """Count a received frame and hand it to the handler (never raises)."""
        if recv_ns is None:
            recv_ns = time.perf_counter_ns()
        with self._count_lock:
            self._counters["received"] += 1
        try:
            self._handler(data, recv_ns)
        except Exception:  # noqa: BLE001 - a bad handler must not kill the link thread
            self._count("handler_errors")

    def _count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` (thread-safe)."""
        with self._count_lock:
            self._counters[name] = self._counters.get(name, 0) + n

    def _open(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _send(self, data: bytes) -> bool:
        raise NotImplementedError
