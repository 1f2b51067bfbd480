"""Receiver-side delay lines of the offline runners.

A :class:`DelayLine` stores time-stamped samples in a ring and returns the value
at ``t - T(t)`` by linear interpolation between the two neighbouring samples,
holding the first value before the history starts and the newest after it ends
(a receiver cannot see the future). :func:`delay_lookup_indices` is its
vectorised form for a uniformly sampled history, which the chapter-3 runner
uses; the delay profiles ``T(t)`` themselves are :mod:`hapbridge.bridge.delay`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hapbridge.errors import ConfigError


class DelayLine:
    """Receiver-side delay line: time-stamped samples in a ring buffer,
    read back at ``t - T`` with linear interpolation.

    Parameters
    ----------
    capacity : int
        Samples kept; must cover the largest delay at the sample rate
        (e.g. 1.5 s at 1 kHz -> >= 1501). Older samples are overwritten.
    width : int, optional
        None for scalar samples; n for vectors of shape (n,).
    initial : float or array_like
        What :meth:`at` returns before any sample was pushed.

    Notes
    -----
    Samples must come in nondecreasing time order; a sample older than the
    newest is dropped and counted in :attr:`dropped` (a real-time receiver
    drops rather than blocks). A sample with the newest time replaces it.
    A query before the oldest kept sample returns the oldest one (the
    first value is held before history starts); a query after the newest
    returns the newest.
    """

    def __init__(self, capacity: int, *, width: int | None = None, initial: Any = 0.0) -> None:
        if not (isinstance(capacity, int) and capacity >= 1):
            raise ConfigError("delay_line.capacity", capacity, "must be an integer >= 1")
        self.capacity = capacity
        self.width = width
        shape = (capacity,) if width is None else (capacity, width)
        self._t = [0.0] * capacity
        self._v = np.zeros(shape)
        self._start = 0
        self._n = 0
        self._initial = float(initial) if width is None else np.broadcast_to(np.asarray(initial, float), (width,)).copy()
        self.dropped = 0

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._start = 0
        self._n = 0

    def push(self, t_s: float, value: Any) -> bool:
        """Append a sample taken at ``t_s``; returns False when it was dropped."""
        cap = self.capacity
        if self._n:
            last = (self._start + self._n - 1) % cap
            t_last = self._t[last]
            if t_s < t_last:
                self.dropped += 1
                return False
            if t_s == t_last:
                self._v[last] = value
                return True
        if self._n < cap:
            i = (self._start + self._n) % cap
            self._n += 1
        else:
            i = self._start
            self._start = (self._start + 1) % cap
        self._t[i] = float(t_s)
        self._v[i] = value
        return True

    def newest_time_s(self) -> float:
        """Time stamp of the newest sample (nan when empty)."""
        if not self._n:
            return math.nan
        return self._t[(self._start + self._n - 1) % self.capacity]

    def at(self, t_s: float):
        """Value at time ``t_s`` (linear interpolation between neighbours)."""
        n = self._n
        if n == 0:
            return self._initial if self.width is None else self._initial.copy()
        cap, start, ts = self.capacity, self._start, self._t
        first = ts[start]
        if t_s <= first:
            return self._get(start)
        last_i = (start + n - 1) % cap
        if t_s >= ts[last_i]:
            return self._get(last_i)
        # binary search for the last logical index k with t[k] <= t_s
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if ts[(start + mid) % cap] <= t_s:
                lo = mid
            else:
                hi = mid
        i0, i1 = (start + lo) % cap, (start + hi) % cap
        t0, t1 = ts[i0], ts[i1]
        w = (t_s - t0) / (t1 - t0)
        v = self._v[i0] * (1.0 - w) + self._v[i1] * w
        return float(v) if self.width is None else v

    def delayed(self, t_now_s: float, delay_s: float):
        """Value at ``t_now_s - delay_s``."""
        return self.at(t_now_s - delay_s)

    def _get(self, i: int):
        v = self._v[i]
        return float(v) if self.width is None else v.copy()


def delay_lookup_indices(t_s: np.ndarray, delay_s: np.ndarray, dt_s: float, *, min_lag: int = 1):
    """Vectorised :meth:`DelayLine.at` for a uniformly sampled history.

    For samples ``x[k]`` taken at ``k dt`` and queried at step ``k`` for time
    ``t_k - T(t_k)``, return ``(i0, w)`` so that the delayed value is
    ``(1 - w) x[i0] + w x[i0 + 1]``. The query is clamped to
    ``[0, k - min_lag]`` (the first sample is held before history starts and a
    receiver at step k holds at most samples up to ``k - min_lag``).
    Indices within 1e-9 of an integer are snapped, so integer-sample constant
    delays are exact.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Step times ``k dt`` (s).
    delay_s : ndarray, shape (n,)
        ``T(t_k)`` (s).
    dt_s : float
    min_lag : int

    Returns
    -------
    i0 : ndarray of int, shape (n,)
    w : ndarray of float, shape (n,), in [0, 1)
    """
    k = np.arange(len(t_s))
    q = (np.asarray(t_s, float) - np.asarray(delay_s, float)) / dt_s
    r = np.round(q)
    q = np.where(np.abs(q - r) < 1e-9, r, q)
    q = np.clip(q, 0.0, np.maximum(k - min_lag, 0).astype(float))
    i0 = np.floor(q).astype(np.int64)
    w = q - i0
    return i0, w
