"""Run statistics of one site: received-sample sequence accounting, delay
samples and their rate of change, percentile summaries, and the stats.json
document.

The real-time thread only appends to preallocated rings
(:class:`Ring`) and updates integer counters; the summaries are computed after
the run (or by the monitor thread from a snapshot).
"""

from __future__ import annotations

import numpy as np

U32 = 1 << 32
HALF = 1 << 31


class Ring:
    """A preallocated float ring: ``append`` never allocates and never page-faults
    (every page is written once here, where ``np.zeros`` alone would leave the kernel
    to map them one by one as the loop first reaches them); the newest ``capacity``
    values are kept.

    Parameters
    ----------
    capacity : int
    """

    __slots__ = ("buf", "n", "capacity")

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.buf = np.full(self.capacity, 0.0)
        self.n = 0

    def append(self, x: float) -> None:
        self.buf[self.n % self.capacity] = x
        self.n += 1

    def values(self) -> np.ndarray:
        """The stored values (a copy), oldest first."""
        if self.n <= self.capacity:
            return self.buf[: self.n].copy()
        i = self.n % self.capacity
        return np.concatenate([self.buf[i:], self.buf[:i]])

    def tail(self, k: int) -> np.ndarray:
        """The newest ``k`` values (a copy), oldest first -- without copying the whole ring."""
        k = min(int(k), self.n, self.capacity)
        end = self.n % self.capacity
        if k <= end:
            return self.buf[end - k:end].copy()
        return np.concatenate([self.buf[self.capacity - (k - end):], self.buf[:end]])


def percentiles(values: np.ndarray, qs=(50, 99)) -> dict:
    """``{"p50": .., "p99": .., "max": ..}`` of the finite values (None when empty)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    out: dict = {}
    for q in qs:
        out[f"p{q}"] = float(np.percentile(v, q)) if v.size else None
    out["max"] = float(v.max()) if v.size else None
    return out


class SeqTracker:
    """Sequence accounting of one received stream: accepted (newest), duplicate,
    reordered (late but unseen), lost (never seen), too old, held jumps, with u32
    wrap-around.

    A 64-frame window of seen sequence numbers distinguishes a duplicate from a
    late (reordered) frame; a gap is counted as lost until the late frame fills it.

    A frame more than ``max_jump`` ahead of the newest is not adopted on its own
    word (one forged or corrupted frame must not move the stream out of the
    real sender's reach): it becomes a candidate, and only ``confirm``
    consecutive frames continuing from it move the stream there (``resyncs``);
    otherwise it is dropped (``seq_jumps``). :meth:`reset` forgets the stream
    (a new peer).

    Parameters
    ----------
    max_jump : int
        Largest forward gap taken at once (frames; 1 s of loss at 1 kHz).
    confirm : int
        Consecutive frames that confirm a larger jump.
    """

    __slots__ = ("highest", "window", "accepted", "duplicates", "reordered", "lost", "too_old", "seq_jumps",
                 "resyncs", "max_jump", "confirm", "_cand", "_cand_n", "_cand_age")

    def __init__(self, max_jump: int = 1000, confirm: int = 3) -> None:
        self.max_jump = int(max_jump)
        self.confirm = int(confirm)
        self.accepted = self.duplicates = self.reordered = self.lost = self.too_old = 0
        self.seq_jumps = self.resyncs = 0
        self.reset()

    def reset(self) -> None:
        """Forget the stream (the counters are kept)."""
        self.highest: int | None = None
        self.window = 0  # bit k set: seq highest-k was seen
        self._cand: int | None = None
        self._cand_n = 0
        self._cand_age = 0

    def observe(self, seq: int) -> int:
        """Classify ``seq``: 1 newest (use it), 0 duplicate, -1 late (reordered, too old
        or an unconfirmed jump: not used)."""
        if self.highest is None:
            self.highest, self.window = seq, 1
            self.accepted += 1
            return 1
        d = (seq - self.highest) % U32
        if d == 0:
            self.duplicates += 1
            return 0
        if d < HALF:  # newer
            if d > self.max_jump:
                return self._jump(seq)
            if d > 1:
                self.lost += d - 1
            self.window = ((self.window << d) | 1) & ((1 << 64) - 1) if d < 64 else 1
            self.highest = seq
            self.accepted += 1
            self._age_candidate()
            return 1
        back = U32 - d  # how far behind the newest
        if back >= 64:
            self.too_old += 1
            return -1
        bit = 1 << back
        if self.window & bit:
            self.duplicates += 1
            return 0
        self.window |= bit
        self.reordered += 1
        self.lost -= 1
        return -1

    def _jump(self, seq: int) -> int:
        cand = self._cand
        if cand is not None and (seq - cand) % U32 == self._cand_n:
            self._cand_n += 1
            if self._cand_n >= self.confirm:  # the sender really is there now
                self.resyncs += 1
                self.highest, self.window = seq, (1 << self._cand_n) - 1
                self.accepted += 1
                self._cand = None
                return 1
        else:
            self._cand, self._cand_n, self._cand_age = seq, 1, 0
        self.seq_jumps += 1
        return -1

    def _age_candidate(self) -> None:
        if self._cand is not None:
            self._cand_age += 1
            if self._cand_age > 4 * self.confirm:  # the real stream went on without it: forget it
                self._cand = None


class DelayRate:
    """Rate of change of the total delay, ``dT/dt``, from block means.

    Per-sample differences are dominated by network jitter (0.3 ms over 1 ms
    would read as a rate of 0.3 even for a constant delay), so delays are
    averaged over blocks of ``block_ns`` of send time and the rate is the
    difference of consecutive block means over the block spacing.

    Parameters
    ----------
    block_ns : int
    """

    __slots__ = ("block_ns", "_start", "_sum", "_n", "_prev_mean", "_prev_t", "rate", "abs_max", "updates")

    def __init__(self, block_ns: int = 50_000_000) -> None:
        self.block_ns = int(block_ns)
        self.abs_max = 0.0
        self.updates = 0
        self.reset()

    def reset(self) -> None:
        """Start the estimate again (a new peer); the maximum and the update count are kept."""
        self._start: int | None = None
        self._sum = 0.0
        self._n = 0
        self._prev_mean: float | None = None
        self._prev_t = 0.0
        self.rate = 0.0

    def add(self, send_ns: int, delay_ns: float) -> bool:
        """Add one sample; True when a new rate was computed."""
        if self._start is None:
            self._start = send_ns
        if send_ns - self._start >= self.block_ns and self._n:
            mean = self._sum / self._n
            t = self._start + 0.5 * self.block_ns
            new = False
            if self._prev_mean is not None:
                self.rate = (mean - self._prev_mean) / (t - self._prev_t)
                a = abs(self.rate)
                if a > self.abs_max:
                    self.abs_max = a
                self.updates += 1
                new = True
            self._prev_mean, self._prev_t = mean, t
            self._start = send_ns
            self._sum = 0.0
            self._n = 0
            self._sum += delay_ns
            self._n += 1
            return new
        self._sum += delay_ns
        self._n += 1
        return False


def site_stats(*, role: str, duration_s: float, loop: dict, link: dict, clock: dict, delay: dict,
               safety: dict, extra: dict | None = None) -> dict:
    """Assemble the stats.json document (its top-level keys are a contract: tools read them)."""
    out = {"role": role, "duration_s": duration_s, "loop": loop, "link": link, "clock": clock,
           "delay_ms": delay, "safety": safety}
    if extra:
        out.update(extra)
    return out
