"""The fixed-rate servo loop: absolute deadlines, a hybrid wait, overrun counting.

Each period the loop calls ``step(now_ns, k)`` and then waits for the next
absolute deadline ``t0 + (k + 1) * period`` (never ``now + period``, so errors do
not accumulate). The wait sleeps until ``spin`` before the deadline and spins the
rest (platform.md: sleep alone is ~90 us late at the median and up to 15 ms at the
tail; the hybrid wait is ~0.1 us / 4-120 us / ~2 ms). A step that starts more than
one period after its deadline is an *overrun*; the missed deadlines are skipped
(re-anchored), not run in a burst.

The loop itself never logs, prints or touches the network; it records each
step's lateness in a preallocated ring, and everything else is the step
function's business. :func:`setup_realtime` asks for SCHED_FIFO and CPU
affinity where permitted and says plainly when not.

Time is injectable: with a :class:`~hapbridge.sim_devices.clock.FakeClock` and
its ``sleep_until`` as the wait, the loop logic is tested without sleeping.
"""

from __future__ import annotations

import ctypes
import gc
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

StepFn = Callable[[int, int], None]
"""``step(now_ns, k)``: one control step at loop time ``now_ns`` (step index ``k``)."""

_RING = 1 << 20  # lateness samples kept for the percentiles (~17 min at 1 kHz)


def hybrid_wait(deadline_ns: int, spin_ns: int, clock: Callable[[], int] = time.perf_counter_ns) -> None:
    """Sleep until ``spin_ns`` before ``deadline_ns``, then busy-wait to it."""
    remaining = deadline_ns - clock() - spin_ns
    if remaining > 0:
        time.sleep(remaining * 1e-9)
    while clock() < deadline_ns:
        pass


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
    spin_ns : int
        Spin window of the hybrid wait.
    max_steps : int, optional
        Stop after this many steps.
    stop : threading.Event, optional
        Set it (from any thread) to stop after the current step.
    """

    def __init__(self, period_ns: int, step: StepFn, *, clock: Callable[[], int] = time.perf_counter_ns,
                 wait: Callable[[int], None] | None = None, spin_ns: int = 200_000,
                 max_steps: int | None = None, stop: threading.Event | None = None) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be > 0")
        self.period_ns = int(period_ns)
        self.step = step
        self.clock = clock
        self.spin_ns = int(spin_ns)
        self.wait = wait if wait is not None else (lambda d: hybrid_wait(d, self.spin_ns, self.clock))
        self.max_steps = max_steps
        self.stop_event = stop if stop is not None else threading.Event()
        self.lateness_ns = np.zeros(_RING, dtype=np.int64)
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
            step(now, k)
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


def setup_realtime(priority: int = 0, cpu: int = -1) -> list[str]:
    """Ask for real-time scheduling for the calling thread; never fail.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority 1..99; 0 leaves the scheduler alone. Under
        SCHED_FIFO use the hybrid wait (a spinning FIFO thread is throttled for
        ~50 ms each second, platform.md).
    cpu : int
        Pin the thread to this CPU; -1 leaves affinity alone.

    Returns
    -------
    list of str
        One message per request saying what was done or why not.
    """
    messages = []
    try:  # halve the sleep error (platform.md); Linux only
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(29, 1, 0, 0, 0) == 0:  # PR_SET_TIMERSLACK = 29
            messages.append("timer slack set to 1 ns")
    except (OSError, AttributeError):
        pass
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            messages.append(f"SCHED_FIFO priority {priority}")
        except (PermissionError, OSError, AttributeError) as exc:
            messages.append(f"SCHED_FIFO priority {priority} not permitted ({exc}); running with the normal scheduler "
                            "(run as root or grant CAP_SYS_NICE / an rtprio limit)")
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            messages.append(f"pinned to CPU {cpu}")
        except (OSError, AttributeError, ValueError) as exc:
            messages.append(f"CPU affinity {cpu} not applied ({exc})")
    return messages


def freeze_gc() -> None:
    """Collect once and move every object made during set-up out of the collector's
    sight (``gc.freeze``), so the loop meets only short generation-0 pauses."""
    gc.collect()
    gc.freeze()
