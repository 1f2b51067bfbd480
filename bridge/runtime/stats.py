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
    """A preallocated float ring: ``append`` never allocates; the newest
    ``capacity`` values are kept.

    Parameters
    ----------
    capacity : int
    """

    __slots__ = ("buf", "n", "capacity")

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.buf = np.zeros(self.capacity, dtype=np.float64)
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
    reordered (late but unseen), lost (never seen), with u32 wrap-around.

    A 64-frame window of seen sequence numbers distinguishes a duplicate from a
    late (reordered) frame; a gap is counted as lost until the late frame fills it.
    """

    __slots__ = ("highest", "window", "accepted", "duplicates", "reordered", "lost", "too_old")

    def __init__(self) -> None:
        self.highest: int | None = None
        self.window = 0  # bit k set: seq highest-k was seen
        self.accepted = 0
        self.duplicates = 0
        self.reordered = 0
        self.lost = 0
        self.too_old = 0

    def observe(self, seq: int) -> int:
        """Classify ``seq``: 1 newest (use it), 0 duplicate, -1 late (reordered or too old)."""
        if self.highest is None:
            self.highest, self.window = seq, 1
            self.accepted += 1
            return 1
        d = (seq - self.highest) % U32
        if d == 0:
            self.duplicates += 1
            return 0
        if d < HALF:  # newer
            if d > 1:
                self.lost += d - 1
            self.window = ((self.window << d) | 1) & ((1 << 64) - 1) if d < 64 else 1
            self.highest = seq
            self.accepted += 1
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

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "duplicates": self.duplicates, "reordered": self.reordered,
                "lost": self.lost, "too_old": self.too_old}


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
        self._start: int | None = None
        self._sum = 0.0
        self._n = 0
        self._prev_mean: float | None = None
        self._prev_t = 0.0
        self.rate = 0.0
        self.abs_max = 0.0
        self.updates = 0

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
