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
