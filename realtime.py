"""Real-time helpers for every periodic thread of hapbridge: the one deadline
wait, timer slack, SCHED_FIFO, CPU pinning and the garbage-collector freeze.

Used by the site loop (:mod:`hapbridge.bridge.runtime.rt_loop`), the Falcon
driver's I/O thread and the Falcon double. Measured on this machine kind
(docs/realtime.md): ``time.sleep`` wakes ~90 us late at the median and up to
15 ms at the tail; sleeping to ``spin`` before the deadline and polling the
rest is ~0.1 us / 4-120 us / ~2 ms. A busy-spinning SCHED_FIFO thread is
frozen ~50 ms each second by the kernel's RT throttling, so the wait always
sleeps first.

- :func:`wait_until_ns`: sleep until ``spin_ns`` before the deadline, then
  poll. ``yield_gil=True`` polls with ``time.sleep(0)``, which releases the GIL
  between polls, so the process' other Python threads are not held off for
  the spin window (a thread spinning in pure Python keeps the GIL for up to
  ``sys.getswitchinterval()``); ``yield_gil=False`` polls the clock only,
  which wakes the most precisely when no other thread needs the GIL.
- :func:`setup_thread` asks for 1 ns timer slack (``prctl(PR_SET_TIMERSLACK)``
  halves the sleep error), SCHED_FIFO and CPU affinity for the calling
  thread; each request gives a :class:`RealtimeResult` saying what was done or
  why not; nothing raises.
- :func:`lock_memory` locks the process' pages in RAM (``mlockall``) so a page
  of the loop's is never swapped out -- only where the lock cannot later make an
  allocation fail (no memlock limit, or root).
- :func:`freeze_gc` collects once and moves every object made during set-up
  out of the collector's sight, so a loop meets only short generation-0 pauses.
"""

from __future__ import annotations

import ctypes
import gc
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


@dataclass(frozen=True)
class RealtimeResult:
    """The outcome of one real-time request.

    Attributes
    ----------
    what : str
        ``"timer_slack"``, ``"fifo"``, ``"affinity"`` or ``"memlock"``.
    ok : bool
        The request was granted.
    detail : str
        What was done, or why not and how to get it.
    """

    what: str
    ok: bool
    detail: str

    def __str__(self) -> str:
        return self.detail


def set_timer_slack(slack_ns: int = 1) -> bool:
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


def request_fifo(priority: int) -> RealtimeResult:
    """Ask for SCHED_FIFO ``priority`` (1..99) for the calling thread; never fail.

    On Linux ``sched_setscheduler(0, ...)`` applies to the calling thread only.
    A FIFO thread is not preempted by ordinary processes, so CPU load elsewhere
    no longer delays its wake-ups; it still needs the GIL, which a preempted
    normal thread of the same process may hold.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return RealtimeResult("fifo", True, f"SCHED_FIFO priority {priority}")
    except (PermissionError, OSError, AttributeError, ValueError) as exc:
        return RealtimeResult("fifo", False, f"SCHED_FIFO priority {priority} not applied ({exc}); normal scheduler "
                                             "(run as root or grant CAP_SYS_NICE / an rtprio limit)")


def pin_cpu(cpu: int) -> RealtimeResult:
    """Pin the calling thread to ``cpu``; never fail."""
    try:
        os.sched_setaffinity(0, {int(cpu)})
        return RealtimeResult("affinity", True, f"pinned to CPU {cpu}")
    except (OSError, AttributeError, ValueError) as exc:
        return RealtimeResult("affinity", False, f"CPU affinity {cpu} not applied ({exc})")


def memlock_limit() -> int | None:
    """The soft ``RLIMIT_MEMLOCK`` in bytes, None for unlimited."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def lock_memory(*, unlock: bool = False) -> RealtimeResult:
    """``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`` for the whole process; never fail.

    Pages are locked as they are touched (``MCL_ONFAULT``: the process' reserved
    but unused address space costs no RAM), and none of them is ever swapped
    out. With ``MCL_FUTURE`` every later allocation counts against
    ``RLIMIT_MEMLOCK``, and one beyond it would fail, so the lock is taken only
    when there is no limit (the service's ``LimitMEMLOCK=infinity``) or as root
    (``CAP_IPC_LOCK``); otherwise nothing changes and the result says why.

    Parameters
    ----------
    unlock : bool
        Undo it at once (``munlockall``): what ``hapbridge check`` does to try it.
    """
    if not sys.platform.startswith("linux"):
        return RealtimeResult("memlock", False, "memory not locked (mlockall is Linux only here)")
    limit = memlock_limit()
    if limit is not None and os.geteuid() != 0:
        return RealtimeResult("memlock", False, f"memory not locked: RLIMIT_MEMLOCK is {limit // 1024} KiB and a "
                                                "locked process could then fail to allocate (the service sets "
                                                "LimitMEMLOCK=infinity; by hand: `ulimit -l unlimited` as root, or "
                                                "a memlock line in /etc/security/limits.d/)")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
            err = ctypes.get_errno()
            return RealtimeResult("memlock", False, f"memory not locked: mlockall failed ({os.strerror(err)})")
        if unlock:
            libc.munlockall()
    except (OSError, AttributeError) as exc:
        return RealtimeResult("memlock", False, f"memory not locked ({exc})")
    return RealtimeResult("memlock", True, "memory locked (mlockall, pages locked as touched)")


def setup_thread(priority: int = 0, cpu: int = -1, *, lock: bool = False) -> list[RealtimeResult]:
    """Timer slack, and SCHED_FIFO / CPU pinning / memory locking where asked, for the calling thread.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority 1..99; 0 leaves the scheduler alone.
    cpu : int
        CPU to pin the thread to; -1 leaves affinity alone.
    lock : bool
        Lock the process' memory (:func:`lock_memory`; process-wide).

    Returns
    -------
    list of RealtimeResult
        One per request, granted or not (nothing raises).
    """
    out = []
    if set_timer_slack(1):
        out.append(RealtimeResult("timer_slack", True, "timer slack set to 1 ns"))
    if priority > 0:
        out.append(request_fifo(priority))
    if cpu >= 0:
        out.append(pin_cpu(cpu))
    if lock:
        out.append(lock_memory())
    return out


def wait_until_ns(deadline_ns: int, spin_ns: int, clock: Callable[[], int] = time.perf_counter_ns, *,
                  yield_gil: bool = True) -> int:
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
    yield_gil : bool
        Poll with ``time.sleep(0)`` (releases the GIL between polls) or with
        the clock alone (see the module docstring).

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
    if yield_gil:
        while now < deadline_ns:
            time.sleep(0)
            now = clock()
    else:
        while now < deadline_ns:
            now = clock()
    return now


def freeze_gc() -> None:
    """Collect once and move every object made so far out of the collector's
    sight (``gc.freeze``), so the loop meets only short generation-0 pauses."""
    gc.collect()
    gc.freeze()




class GcWatch:
    """Record when the cyclic garbage collector runs (``gc.callbacks``), so a
    late loop step can be checked against the collections around it.

    Parameters
    ----------
    clock : callable
        Monotonic ns clock.
    maxlen : int
        Collections kept (the counts go on beyond it).

    Attributes
    ----------
    windows : deque of (start_ns, end_ns, generation)
    counts : list of int
        Collections per generation.
    """

    def __init__(self, clock: Callable[[], int] = time.perf_counter_ns, maxlen: int = 100_000) -> None:
        from collections import deque

        self.clock = clock
        self.windows: deque = deque(maxlen=maxlen)
        self.counts = [0, 0, 0]
        self._start = 0

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._start = self.clock()
        else:
            gen = int(info.get("generation", 0))
            self.counts[min(gen, 2)] += 1
            self.windows.append((self._start, self.clock(), gen))

    def __enter__(self) -> "GcWatch":
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc) -> None:
        try:
            gc.callbacks.remove(self._callback)
        except ValueError:
            pass

    def summary(self) -> dict:
        """Collections per generation and the longest pause (ms)."""
        pauses = [(e - s) * 1e-6 for s, e, _ in self.windows]
        return {"collections": list(self.counts), "pause_ms_max": max(pauses) if pauses else None}


__all__ = ["GcWatch", "RealtimeResult", "freeze_gc", "lock_memory", "memlock_limit", "pin_cpu", "request_fifo",
           "set_timer_slack", "setup_thread", "wait_until_ns"]
