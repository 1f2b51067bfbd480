"""Precise waits for the Falcon I/O thread and its double, without holding the GIL.

``time.sleep`` on this machine kind wakes ~90 us late at the median and ~210 us
at p99 (/work/shared/spec/platform.md), mostly the kernel's default 50 us
timer slack plus scheduling. Two remedies, both per thread:

- :func:`set_thread_timer_slack` asks the kernel for 1 ns timer slack for the
  calling thread (``prctl(PR_SET_TIMERSLACK)``, Linux; best effort).
- :func:`wait_until_ns` sleeps until ``spin_ns`` before the deadline, then
  polls the clock. Each poll calls ``time.sleep(0)``, which releases the GIL,
  so the other Python threads of the process (the caller's servo loop, the
  driver's I/O thread when the double runs in the same process) are not held
  off for the spin window the way a plain ``while clock() < t: pass`` would
  hold them (a spinning thread keeps the GIL up to ``sys.getswitchinterval()``,
  5 ms by default).
- :func:`set_thread_fifo` asks for SCHED_FIFO for the calling thread, so that
  other processes' CPU load does not delay its wake-ups.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

_PR_SET_TIMERSLACK = 29


def set_thread_timer_slack(slack_ns: int = 1) -> bool:
    """Set the calling thread's timer slack (ns); return whether the kernel accepted it.

    Linux only (``prctl(PR_SET_TIMERSLACK)``); elsewhere, or when libc cannot
    be loaded, nothing changes and ``False`` is returned.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(int(slack_ns)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_thread_fifo(priority: int) -> str:
    """Ask for SCHED_FIFO ``priority`` (1..99) for the calling thread; never fail.

    On Linux ``sched_setscheduler(0, ...)`` applies to the calling thread only.
    A FIFO thread is not preempted by ordinary processes, so CPU load elsewhere
    no longer delays its wake-ups; it still needs the GIL, which a preempted
    normal thread of the same process may hold.

    Returns
    -------
    str
        What was done, or why not (no permission: run as root or grant
        CAP_SYS_NICE / an rtprio limit).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return f"SCHED_FIFO priority {priority}"
    except (PermissionError, OSError, AttributeError, ValueError) as exc:
        return (f"SCHED_FIFO priority {priority} not applied ({exc}); normal scheduler "
                "(run as root or grant CAP_SYS_NICE / an rtprio limit)")


def wait_until_ns(deadline_ns: int, spin_ns: int, clock=time.perf_counter_ns) -> int:
    """Wait until ``clock() >= deadline_ns``: sleep to ``spin_ns`` before it, then poll.

    Parameters
    ----------
    deadline_ns : int
        Absolute time on ``clock`` (ns).
    spin_ns : int
        Length of the polling window before the deadline (ns); 0 sleeps the
        whole way (cheapest in CPU, least precise).
    clock : callable
        Monotonic clock in ns (``time.perf_counter_ns``).

    Returns
    -------
    int
        ``clock()`` when the wait ended (ns), at or after ``deadline_ns``
        unless the deadline had already passed.
    """
    now = clock()
    remaining = deadline_ns - now - spin_ns
    if remaining > 0:
        time.sleep(remaining * 1e-9)
        now = clock()
    while now < deadline_ns:
        time.sleep(0)  # releases the GIL between polls
        now = clock()
    return now


__all__ = ["set_thread_fifo", "set_thread_timer_slack", "wait_until_ns"]
