"""The send side of a site: a bounded outbox the loop writes to and a sender
thread that drains it into the link, so the loop never waits on the network."""

from __future__ import annotations

import threading
from collections import deque

from hapbridge.realtime import setup_thread


class Outbox:
    """Frames for the sender thread: a bounded deque and a wake-up event.

    An item is the frame's bytes, or a function returning them that the sender
    calls just before sending (clock pings and pongs stamp their send time so).
    ``put`` never blocks; when full the oldest frame is dropped and counted.
    """

    def __init__(self, maxlen: int = 4096) -> None:
        self.q: deque = deque(maxlen=maxlen)
        self.event = threading.Event()
        self.dropped = 0

    def put(self, data) -> None:
        if len(self.q) == self.q.maxlen:
            self.dropped += 1
        self.q.append(data)
        if not self.event.is_set():  # set() takes a lock; the sender clears before it drains
            self.event.set()


class Sender(threading.Thread):
    """Drains an :class:`Outbox` into ``link.send`` until stopped.

    :meth:`finish` sends everything still queued (the goodbye frame among it)
    and then ends the thread: nothing is left behind and nothing waits for a
    fixed time.

    Parameters
    ----------
    outbox : Outbox
    link : Link
    priority : int
        SCHED_FIFO priority of the thread (0: the normal scheduler).
    """

    def __init__(self, outbox: Outbox, link, priority: int = 0) -> None:
        super().__init__(name="hapbridge-sender", daemon=True)
        self.outbox = outbox
        self.link = link
        self.priority = priority
        self._finishing = threading.Event()

    def run(self) -> None:
        if self.priority > 0:
            setup_thread(self.priority)
        q = self.outbox.q
        ev = self.outbox.event
        send = self.link.send
        while True:
            ev.wait(0.1)
            ev.clear()
            while q:
                item = q.popleft()
                send(item() if callable(item) else item)
            if self._finishing.is_set() and not q:
                return

    def finish(self, timeout_s: float = 1.0) -> bool:
        """Send what is queued, stop the thread; False if it did not end in time."""
        self._finishing.set()
        self.outbox.event.set()
        if self.is_alive():
            self.join(timeout_s)
        return not self.is_alive()
