"""The fixed-rate servo loop: absolute deadlines, the one deadline wait, overrun counting.

Each period the loop calls ``step(now_ns, late_ns)`` and then waits for the next
absolute deadline ``t0 + (k + 1) * period`` (never ``now + period``, so errors do
not accumulate) with :func:`hapbridge.realtime.wait_until_ns` (sleep until
``spin`` before the deadline, then poll the clock). A step that starts more
than one period after its deadline is an *overrun*; the missed deadlines are
skipped (re-anchored), not run in a burst.

The loop itself never logs, prints or touches the network; it records each
step's lateness in a preallocated ring, and everything else is the step
function's business. Real-time scheduling for the loop thread is
:func:`hapbridge.realtime.setup_thread`.

Time is injectable: with a :class:`~hapbridge.sim_devices.clock.FakeClock` and
its ``sleep_until`` as the wait, the loop logic is tested without sleeping.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hapbridge.realtime import wait_until_ns

StepFn = Callable[[int, int], None]
"""``step(now_ns, late_ns)``: one control step at loop time ``now_ns``, started
``late_ns`` after its deadline."""

_RING = 1 << 20  # lateness samples kept for the percentiles (~17 min at 1 kHz)


@dataclass
class LoopStats:
    """Per-run loop statistics.

    Attributes
    ----------
    rate_hz : float
    steps : int
    overruns : int
        Steps that began more than one period after their deadline.
    skipped_deadlines : int
        Deadlines dropped by re-anchoring after overruns.
    period_error_us : dict
        ``p50``, ``p99``, ``max`` of the lateness of each step's start against its
        deadline (us).
    """

    rate_hz: float
    steps: int
    overruns: int
    skipped_deadlines: int
    period_error_us: dict

    def as_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "steps": self.steps, "overruns": self.overruns,
                "skipped_deadlines": self.skipped_deadlines, "period_error_us": dict(self.period_error_us)}


class RtLoop:
    """Run ``step`` at a fixed rate until stopped.

    Parameters
    ----------
    period_ns : int
        Loop period (1_000_000 for 1 kHz).
    step : StepFn
    clock : callable, optional
        Monotonic ns clock (``time.perf_counter_ns``).
    wait : callable, optional
        ``wait(deadline_ns)``; default the hybrid wait on ``clock``.
    spin_ns : int, optional
        Spin window of the hybrid wait (needed without ``wait``; a site's is
        :meth:`~hapbridge.bridge.config.LoopConfig.spin_ns`).
    max_steps : int, optional
        Stop after this many steps.
    stop : threading.Event, optional
        Set it (from any thread) to stop after the current step.
    """

    def __init__(self, period_ns: int, step: StepFn, *, clock: Callable[[], int] = time.perf_counter_ns,
                 wait: Callable[[int], None] | None = None, spin_ns: int | None = None,
                 max_steps: int | None = None, stop: threading.Event | None = None) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be > 0")
        if wait is None and spin_ns is None:
            raise ValueError("the hybrid wait needs spin_ns (or give wait)")
        self.period_ns = int(period_ns)
        self.step = step
        self.clock = clock
        self.spin_ns = int(spin_ns or 0)
        self.wait = wait if wait is not None else (
            lambda d: wait_until_ns(d, self.spin_ns, self.clock, yield_gil=False))
        self.max_steps = max_steps
        self.stop_event = stop if stop is not None else threading.Event()
        self.lateness_ns = np.full(_RING, 0, dtype=np.int64)  # written now: no page faults in the loop
        self.steps = 0
        self.overruns = 0
        self.skipped = 0
        self.t0_ns = 0
        self.late_ns = 0

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> LoopStats:
        """Run until stopped or ``max_steps``; return the statistics."""
        period = self.period_ns
        clock = self.clock
        step = self.step
        lat = self.lateness_ns
        stop = self.stop_event
        max_steps = self.max_steps if self.max_steps is not None else -1
        self.t0_ns = deadline = clock()
        k = 0
        while not stop.is_set() and k != max_steps:
            now = clock()
            late = now - deadline
            lat[k & (_RING - 1)] = late
            if late > period:
                self.overruns += 1
                missed = late // period
                self.skipped += int(missed)
                deadline += missed * period  # re-anchor: skip, never burst
            self.late_ns = late
            step(now, late)
            k += 1
            self.steps = k
            deadline += period
            self.wait(deadline)
        return self.stats()

    def stats(self) -> LoopStats:
        n = min(self.steps, _RING)
        if n:
            us = self.lateness_ns[:n] * 1e-3
            pe = {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}
        else:
            pe = {"p50": None, "p99": None, "max": None}
        return LoopStats(1e9 / self.period_ns, self.steps, self.overruns, self.skipped, pe)
