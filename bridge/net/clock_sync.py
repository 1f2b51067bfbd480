"""NTP-style clock-offset estimation between two sites (pure logic, no I/O).

One exchange gives four timestamps (ns): ``t1`` ping sent (local clock),
``t2`` ping received and ``t3`` pong sent (peer clock), ``t4`` pong received
(local clock). With the peer clock ahead of the local one by ``theta`` and
one-way delays ``d_out, d_back >= 0``::

    t2 = t1 + theta + d_out
    t4 = t3 - theta + d_back

so, exactly (RFC 5905, section 8)::

    offset_i = ((t2 - t1) + (t3 - t4)) / 2     = theta + (d_out - d_back) / 2
    rtt_i    = (t4 - t1) - (t3 - t2)           = d_out + d_back

and causality bounds the truth: ``t3 - t4 <= theta <= t2 - t1``, an interval
of width ``rtt_i`` centred on ``offset_i``. The estimator keeps the last
``window`` exchanges, uses the ``best`` of them with the smallest RTT (queueing
delay only ever adds, so they are the least biased) and reports the midpoint
of the intersection of their causality intervals: ``offset_ns``, with
``uncertainty_ns`` its half-width — a hard bound when the clocks do not drift
within the window. If the intervals do not intersect (a clock stepped or
drifted), it falls back to the min-RTT sample and widens the uncertainty by
the disagreement (``consistent`` is then False).

Example::

    est = ClockOffsetEstimator(window=32, best=8)
    est.add(t1, t2, t3, t4)              # after each pong
    e = est.estimate()                   # ClockEstimate or None
    local_ns = est.to_local_ns(remote_send_ns)   # remote_ns - offset_ns

On one host ``time.perf_counter_ns`` is CLOCK_MONOTONIC in every process, so
the true offset between two local processes is 0.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple


class ClockEstimate(NamedTuple):
    """Result of :meth:`ClockOffsetEstimator.estimate`.

    Attributes
    ----------
    offset_ns : int
        Peer clock minus local clock (ns).
    uncertainty_ns : int
        Half-width of the interval known to contain the true offset (ns).
    rtt_ns : int
        Smallest round-trip time among the samples used (ns).
    count : int
        Samples in the window.
    used : int
        Samples the estimate is built from.
    consistent : bool
        False if the used samples' causality intervals do not overlap.
    """

    offset_ns: int
    uncertainty_ns: int
    rtt_ns: int
    count: int
    used: int
    consistent: bool


class ClockOffsetEstimator:
    """Windowed minimum-RTT clock-offset estimator.

    Parameters
    ----------
    window : int
        Number of recent exchanges kept (at 4 pings/s, 32 is 8 s: short enough
        that crystal drift of ~10 ppm moves the offset < 100 us).
    best : int
        How many lowest-RTT exchanges of the window the estimate uses.
    max_rtt_ns : int
        Exchanges with a longer round trip are refused (counted).
    """

    def __init__(self, window: int = 32, best: int = 8, max_rtt_ns: int = 1_000_000_000) -> None:
        if window < 1 or best < 1 or best > window:
            raise ValueError(f"need 1 <= best ({best}) <= window ({window})")
        if max_rtt_ns <= 0:
            raise ValueError(f"max_rtt_ns {max_rtt_ns} must be > 0")
        self.window = int(window)
        self.best = int(best)
        self.max_rtt_ns = int(max_rtt_ns)
        self._samples: deque[tuple[int, int, int]] = deque(maxlen=self.window)  # (rtt, lo, hi)
        self.rejected = 0
        self._cache: ClockEstimate | None = None

    def add(self, t1: int, t2: int, t3: int, t4: int) -> bool:
        """Add one exchange (int ns); returns False (and counts) if impossible.

        Refused: ``t4 < t1``, ``t3 < t2``, a negative RTT or one above
        ``max_rtt_ns``.
        """
        t1, t2, t3, t4 = int(t1), int(t2), int(t3), int(t4)
        rtt = (t4 - t1) - (t3 - t2)
        if t4 < t1 or t3 < t2 or rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected += 1
            return False
        self._samples.append((rtt, t3 - t4, t2 - t1))
        self._cache = None
        return True

    def reset(self) -> None:
        """Forget all samples (e.g. after the peer restarted)."""
        self._samples.clear()
        self._cache = None

    @property
    def count(self) -> int:
        return len(self._samples)

    def estimate(self) -> ClockEstimate | None:
        """The current estimate, or None before the first sample."""
        if self._cache is not None:
            return self._cache
        if not self._samples:
            return None
        used = sorted(self._samples)[: self.best]
        lo = max(s[1] for s in used)
        hi = min(s[2] for s in used)
        rtt_min, lo0, hi0 = used[0]
        if lo <= hi:
            offset = (lo + hi) // 2
            unc = hi - offset
            consistent = True
        else:
            offset = (lo0 + hi0) // 2
            unc = (hi0 - offset) + (lo - hi)
            consistent = False
        self._cache = ClockEstimate(offset, unc, rtt_min, len(self._samples), len(used), consistent)
        return self._cache

    @property
    def offset_ns(self) -> int | None:
        e = self.estimate()
        return None if e is None else e.offset_ns

    @property
    def uncertainty_ns(self) -> int | None:
        e = self.estimate()
        return None if e is None else e.uncertainty_ns

    @property
    def rtt_ns(self) -> int | None:
        e = self.estimate()
        return None if e is None else e.rtt_ns

    def to_local_ns(self, remote_ns: int) -> int | None:
        """A peer-clock time on the local clock: ``remote_ns - offset_ns``
        (None before the first sample)."""
        e = self.estimate()
        return None if e is None else int(remote_ns) - e.offset_ns


def to_local_ns(remote_ns: int, offset_ns: int) -> int:
    """``remote_ns - offset_ns``: a peer-clock time on the local clock."""
    return int(remote_ns) - int(offset_ns)


def exchange_offset(t1: int, t2: int, t3: int, t4: int) -> tuple[int, int]:
    """(offset_ns, rtt_ns) of one exchange (floor division)."""
    return ((t2 - t1) + (t3 - t4)) // 2, (t4 - t1) - (t3 - t2)
