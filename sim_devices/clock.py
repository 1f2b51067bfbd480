"""A fake monotonic clock for simulations and loop tests (lerobot's FakeClock habit)."""

from __future__ import annotations


class FakeClock:
    """A clock that moves only when told to.

    Call it to read the time (integer ns, like ``time.perf_counter_ns``);
    :meth:`advance` moves it forward; :meth:`sleep_until` is the fake loop's wait.
    """

    def __init__(self, start_ns: int = 0) -> None:
        self.now_ns = int(start_ns)

    def __call__(self) -> int:
        return self.now_ns

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError("a monotonic clock cannot go back")
        self.now_ns += int(round(dt_s * 1e9))

    def advance_ns(self, dt_ns: int) -> None:
        if dt_ns < 0:
            raise ValueError("a monotonic clock cannot go back")
        self.now_ns += int(dt_ns)

    def sleep_until(self, deadline_ns: int) -> None:
        if deadline_ns > self.now_ns:
            self.now_ns = int(deadline_ns)


MAX_CATCH_UP_S = 0.5
"""A gap between two calls of a clocked double longer than this is a stalled
process: the plant jumps to the present holding its state (and counts it)."""


def catch_up(now_ns: int, last_ns: int, substep_s: float, max_gap_s: float = MAX_CATCH_UP_S) -> tuple[int, float]:
    """How a double integrates from ``last_ns`` to the clock's ``now_ns``.

    Returns
    -------
    n : int
        Sub-steps to take (0: nothing to do; -1: a stall longer than ``max_gap_s``,
        jump without integrating).
    h_s : float
        Their length, ``(now - last) / n`` (s), as close to ``substep_s`` as an integer count allows.
    """
    dt = (now_ns - last_ns) * 1e-9
    if dt <= 0.0:
        return 0, 0.0
    if dt > max_gap_s:
        return -1, 0.0
    n = max(1, int(round(dt / substep_s)))
    return n, dt / n
