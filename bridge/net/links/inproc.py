"""In-process link: two :class:`InprocLink` ends joined by bounded queues.

Each end delivers received frames on its own thread (like a real link), so
handlers see the same threading as with TCP or zenoh. A full queue drops the
frame (``send`` returns False), it never blocks the sender.

Example::

    from hapbridge.bridge.net.links import inproc
    a, b = inproc.pair()
    b.set_handler(lambda data, recv_ns: print(data))
    a.open(); b.open()
    a.send(b"frame")
    a.close(); b.close()

``make_link({"kind": "inproc", "name": "demo"}, role=...)`` joins the two
roles of one name through a process-wide table, so two daemons in one process
(the demo, tests) can find each other without sockets.
"""

from __future__ import annotations

import queue
import threading
import time

from hapbridge.bridge.net.links.base import Link
from hapbridge.errors import LinkError

_QUEUE_FRAMES = 4096
_STOP = object()

_hub_lock = threading.Lock()
_hub: dict[tuple[str, str], "InprocLink"] = {}


class InprocLink(Link):
    """One end of an in-process link.

    Parameters
    ----------
    role : str
        This end's role ("master" or "slave").
    queue_frames : int
        Capacity of this end's receive queue; beyond it frames are dropped.
    name : str or None
        If given, the end registers under (name, role) when opened and pairs
        with the other role's end of the same name.
    """

    kind = "inproc"

    def __init__(self, role: str = "master", *, queue_frames: int = _QUEUE_FRAMES, name: str | None = None) -> None:
        super().__init__(role)
        self.peer: InprocLink | None = None
        self.name = name
        self._queue: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._thread: threading.Thread | None = None
        self._ever_paired = False

    def _open(self) -> None:
        if self.name is not None:
            with _hub_lock:
                if (self.name, self.role) in _hub:
                    raise LinkError(f"inproc link {self.name!r}: role {self.role!r} is already open")
                _hub[(self.name, self.role)] = self
                for (name, role), other in _hub.items():
                    if name == self.name and other is not self:
                        self._pair_with(other)
                        other._pair_with(self)
        self._thread = threading.Thread(target=self._run, name=f"inproc-{self.role}", daemon=True)
        self._thread.start()

    def _pair_with(self, other: "InprocLink") -> None:
        if self._ever_paired:
            self._count("reconnects")
        self._ever_paired = True
        self.peer = other

    def _run(self) -> None:
        get = self._queue.get
        while True:
            item = get()
            if item is _STOP:
                return
            self._deliver(item, time.perf_counter_ns())

    def _send(self, data: bytes) -> bool:
        peer = self.peer
        if peer is None or not peer.is_open:
            return False
        try:
            peer._queue.put_nowait(bytes(data))
        except queue.Full:
            return False
        return True

    def connected(self) -> bool:
        peer = self.peer
        return peer is not None and peer.is_open

    def _close(self) -> None:
        if self.name is not None:
            with _hub_lock:
                if _hub.get((self.name, self.role)) is self:
                    del _hub[(self.name, self.role)]
        while True:
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def pair(*, queue_frames: int = _QUEUE_FRAMES) -> tuple[InprocLink, InprocLink]:
    """Two linked ends (master, slave), not yet opened."""
    a = InprocLink("master", queue_frames=queue_frames)
    b = InprocLink("slave", queue_frames=queue_frames)
    a.peer, b.peer = b, a
    return a, b


def from_config(t, role: str) -> InprocLink:
    """Build from a validated ``[link]`` :class:`~hapbridge.validate.Table`."""
    name = t.string("name", "default")
    queue_frames = t.integer("queue_frames", _QUEUE_FRAMES, minimum=1, maximum=1 << 20)
    return InprocLink(role, queue_frames=queue_frames, name=name)
