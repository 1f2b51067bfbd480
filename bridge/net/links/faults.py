"""Fault injection around any link: loss, duplication, adjacent reordering and
a constant extra delay, seeded and counted.

Example::

    from hapbridge.bridge.net.links import inproc, faults
    a, b = inproc.pair()
    fa = faults.FaultyLink(a, loss=0.1, duplicate=0.05, reorder=0.05, seed=1)
    fa.open(); b.open()
    for f in frames:
        fa.send(f)
    fa.faults   # {"lost": .., "duplicated": .., "reordered": .., "delayed": ..}

Semantics (per direction the faults apply to, see ``direction``), for each
frame in order, with one seeded ``random.Random``:

1. with probability ``loss`` the frame is dropped (``lost`` += 1);
2. otherwise with probability ``duplicate`` it is emitted twice in a row
   (``duplicated`` += 1);
3. if no frame is held back, with probability ``reorder`` the frame (with its
   duplicate) is held back and emitted right after the next frame that is
   emitted (``reordered`` += 1 when that happens; a frame still held at
   ``close`` is emitted then, not counted as reordered);
4. with ``delay_s`` > 0 every emitted frame is passed on ``delay_s`` later by
   a timer thread (``delayed`` += 1), preserving order.

So a receiver sees ``sent - lost + duplicated`` frames, and exactly
``reordered`` distinct frames arrive after a frame that was sent later.
``send`` returns False for a frame lost by injection (it is counted in
``send_dropped`` as a real drop would be).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import threading
import time

from hapbridge.bridge.net.links.base import Link
from hapbridge.errors import ConfigError

DIRECTIONS = ("send", "receive", "both")


class _Injector:
    """The per-direction fault state machine; ``emit(data)`` is the next stage."""

    def __init__(self, emit, rng: random.Random, loss: float, duplicate: float, reorder: float,
                 delay_s: float, counts: dict, lock: threading.Lock, scheduler: "_Delayer | None") -> None:
        self.emit = emit
        self.rng = rng
        self.loss = loss
        self.duplicate = duplicate
        self.reorder = reorder
        self.delay_s = delay_s
        self.counts = counts
        self.lock = lock
        self.scheduler = scheduler
        self.held: list | None = None

    def _out(self, data) -> bool:
        if self.scheduler is not None:
            with self.lock:
                self.counts["delayed"] += 1
            self.scheduler.schedule(self.delay_s, self.emit, data)
            return True
        return bool(self.emit(data))

    def push(self, data) -> bool:
        with self.lock:
            rng = self.rng
            if rng.random() < self.loss:
                self.counts["lost"] += 1
                return False
            group = [data]
            if rng.random() < self.duplicate:
                self.counts["duplicated"] += 1
                group.append(data)
            if self.held is None and rng.random() < self.reorder:
                self.held = group
                return True
            release = self.held
            self.held = None
        ok = True
        for d in group:
            ok = self._out(d) and ok
        if release is not None:
            with self.lock:
                self.counts["reordered"] += 1
            for d in release:
                self._out(d)
        return ok

    def flush(self) -> None:
        with self.lock:
            release, self.held = self.held, None
        for d in release or ():
            self._out(d)


class _Delayer:
    """A timer thread passing items on at absolute deadlines (FIFO for equal delays)."""

    def __init__(self) -> None:
        self._heap: list = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="link-delay", daemon=True)
        self._thread.start()

    def schedule(self, delay_s: float, fn, data) -> None:
        due = time.perf_counter() + delay_s
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._seq), fn, data))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.perf_counter()):
                    timeout = None if not self._heap else max(0.0, self._heap[0][0] - time.perf_counter())
                    self._cv.wait(timeout)
                if self._stop:
                    return
                _, _, fn, data = heapq.heappop(self._heap)
            try:
                fn(data)
            except Exception:  # noqa: BLE001 - the timer thread must survive
                pass

    def close(self, drain: bool = True) -> None:
        if drain:
            deadline = time.perf_counter() + 2.0
            while self._heap and time.perf_counter() < deadline:
                time.sleep(0.001)
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5.0)


def _probability(key: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 1.0):
        raise ConfigError(key, v, "must be a probability in [0, 1]")
    return float(v)


class FaultyLink(Link):
    """Wrap ``inner`` and inject faults on its sent and/or received frames.

    Parameters
    ----------
    inner : Link
        The real link (this wrapper owns it: open/close go through).
    loss, duplicate, reorder : float
        Probabilities in [0, 1] (see module docstring).
    delay_s : float
        Constant extra one-way delay (s), >= 0.
    seed : int
        Seed of the fault generator (each direction gets its own stream).
    direction : {"send", "receive", "both"}
        Which frames the faults apply to.
    """

    kind = "faulty"

    def __init__(self, inner: Link, loss: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0,
                 delay_s: float = 0.0, seed: int = 0, direction: str = "send") -> None:
        super().__init__(inner.role)
        self.inner = inner
        self.loss = _probability("faults.loss", loss)
        self.duplicate = _probability("faults.duplicate", duplicate)
        self.reorder = _probability("faults.reorder", reorder)
        if isinstance(delay_s, bool) or not isinstance(delay_s, (int, float)) or not math.isfinite(delay_s) or delay_s < 0:
            raise ConfigError("faults.delay_s", delay_s, "must be a finite number >= 0")
        self.delay_s = float(delay_s)
        if direction not in DIRECTIONS:
            raise ConfigError("faults.direction", direction, f"must be one of {list(DIRECTIONS)}")
        self.direction = direction
        self.seed = seed
        self.faults = {"lost": 0, "duplicated": 0, "reordered": 0, "delayed": 0}
        self.faults_received = {"lost": 0, "duplicated": 0, "reordered": 0, "delayed": 0}
        self._delayer: _Delayer | None = None
        self._tx: _Injector | None = None
        self._rx: _Injector | None = None
        self.kind = f"faulty({inner.kind})"

    @classmethod
    def from_config(cls, inner: Link, t) -> "FaultyLink":
        """From a ``[link.faults]`` :class:`~hapbridge.validate.Table`."""
        link = cls(
            inner,
            loss=_probability(t.key("loss"), t.raw("loss", 0.0)),
            duplicate=_probability(t.key("duplicate"), t.raw("duplicate", 0.0)),
            reorder=_probability(t.key("reorder"), t.raw("reorder", 0.0)),
            delay_s=t.number("delay_s", 0.0, nonneg=True),
            seed=t.integer("seed", 0),
            direction=t.string("direction", "send", choices=DIRECTIONS),
        )
        t.reject_unknown()
        return link

    def _open(self) -> None:
        if self.delay_s > 0:
            self._delayer = _Delayer()
        rng_tx = random.Random(f"{self.seed}/send")
        rng_rx = random.Random(f"{self.seed}/receive")
        if self.direction in ("send", "both"):
            self._tx = _Injector(self.inner.send, rng_tx, self.loss, self.duplicate, self.reorder,
                                 self.delay_s, self.faults, threading.Lock(), self._delayer)
        if self.direction in ("receive", "both"):
            self._rx = _Injector(self._deliver_now, rng_rx, self.loss, self.duplicate, self.reorder,
                                 self.delay_s, self.faults_received, threading.Lock(), self._delayer)
            self.inner.set_handler(self._on_inner_receive)
        else:
            self.inner.set_handler(self._deliver)
        self.inner.open()

    def set_handshake(self, hello, check) -> None:
        """The handshake is the inner link's (faults act on what flows after it)."""
        super().set_handshake(hello, check)
        self.inner.set_handshake(hello, check)

    def _on_inner_receive(self, data: bytes, recv_ns: int) -> None:
        self._rx.push((data, recv_ns))

    def _deliver_now(self, item) -> bool:
        data, recv_ns = item
        if self.delay_s > 0:
            recv_ns = time.perf_counter_ns()
        self._deliver(data, recv_ns)
        return True

    def _send(self, data: bytes) -> bool:
        if self._tx is None:
            return self.inner.send(data)
        return self._tx.push(data)

    def connected(self) -> bool:
        return self.inner.connected()

    def where(self) -> str:
        return self.inner.where()

    def diagnosis(self) -> dict:
        return self.inner.diagnosis()

    @property
    def stats(self) -> dict:
        d = super().stats
        inner = self.inner.stats
        d["inner"] = inner
        d["reconnects"] = inner.get("reconnects", 0)
        for k, v in inner.items():
            if k.startswith("handshake_"):
                d[k] = v
        d.update({f"fault_{k}": v for k, v in self.faults.items()})
        d.update({f"fault_rx_{k}": v for k, v in self.faults_received.items()})
        return d

    def _close(self) -> None:
        for inj in (self._tx, self._rx):
            if inj is not None:
                inj.flush()
        if self._delayer is not None:
            self._delayer.close(drain=True)
        self.inner.close()
