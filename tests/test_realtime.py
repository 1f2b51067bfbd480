"""The waits of the Falcon I/O thread and its double: never early, GIL released while polling,
per-thread timer slack and SCHED_FIFO. No speed assertions (those are in bench/bench_falcon.py)."""

import ctypes
import os
import sys
import threading
import time

import pytest

from hapbridge.realtime import request_fifo, set_timer_slack, setup_thread, wait_until_ns


def _in_thread(fn):
    out = {}

    def run():
        out["value"] = fn()

    t = threading.Thread(target=run)
    t.start()
    t.join(10.0)
    return out["value"]


@pytest.mark.parametrize("spin_ns", [0, 500_000, 5_000_000])
def test_wait_never_returns_before_the_deadline(spin_ns):
    for _ in range(20):
        deadline = time.perf_counter_ns() + 2_000_000
        woke = wait_until_ns(deadline, spin_ns)
        assert woke >= deadline
        assert time.perf_counter_ns() >= deadline


def test_wait_for_a_past_deadline_returns_the_time_now():
    before = time.perf_counter_ns()
    woke = wait_until_ns(before - 1_000_000, 100_000)
    assert before <= woke <= time.perf_counter_ns()


def test_polling_releases_the_gil():
    """With a 1 s switch interval a thread polling while holding the GIL would starve a
    thread that wakes every millisecond for the whole 0.3 s window; this one must not."""
    ticks = []
    stop = threading.Event()

    def ticker():
        while not stop.is_set():
            time.sleep(0.001)
            ticks.append(time.perf_counter_ns())

    previous = sys.getswitchinterval()
    sys.setswitchinterval(1.0)
    t = threading.Thread(target=ticker)
    try:
        t.start()
        time.sleep(0.05)
        start = time.perf_counter_ns()
        deadline = start + 300_000_000
        wait_until_ns(deadline, 300_000_000)  # poll the whole window
        during = sum(1 for x in ticks if start < x < deadline)
    finally:
        stop.set()
        t.join()
        sys.setswitchinterval(previous)
    assert during >= 10  # nominal ~250; a GIL-holding spin gives 0


def _get_timer_slack_ns():
    return ctypes.CDLL(None, use_errno=True).prctl(30, 0, 0, 0, 0)  # PR_GET_TIMERSLACK: this thread's


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_TIMERSLACK) is Linux")
def test_timer_slack_is_set_for_the_calling_thread_only():
    def probe():
        ok = set_timer_slack(1)
        return ok, _get_timer_slack_ns()

    main_before = _get_timer_slack_ns()
    ok, slack = _in_thread(probe)
    assert ok and slack == 1
    assert _get_timer_slack_ns() == main_before


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="POSIX scheduling API")
def test_fifo_request_reports_what_the_thread_got_and_leaves_the_caller_alone():
    main_before = os.sched_getscheduler(0)

    def probe():
        return request_fifo(5), os.sched_getscheduler(0)

    res, policy = _in_thread(probe)
    msg = str(res)
    if policy == os.SCHED_FIFO:
        assert res.ok and msg == "SCHED_FIFO priority 5"
    else:
        assert not res.ok and "not applied" in msg and "CAP_SYS_NICE" in msg
    assert os.sched_getscheduler(0) == main_before


def test_fifo_refusal_is_a_message_not_an_exception():
    res = _in_thread(lambda: request_fifo(1000))
    assert not res.ok and "not applied" in str(res)


def test_setup_thread_reports_each_request():
    results = _in_thread(lambda: setup_thread(priority=0, cpu=-1))
    assert {r.what for r in results} <= {"timer_slack"}
    results = _in_thread(lambda: setup_thread(priority=1000, cpu=10**6))
    by = {r.what: r for r in results}
    assert not by["fifo"].ok and not by["affinity"].ok and "not applied" in by["affinity"].detail


def test_wait_until_without_yielding_the_gil_is_also_never_early():
    for _ in range(20):
        deadline = time.perf_counter_ns() + 300_000
        assert wait_until_ns(deadline, 100_000, yield_gil=False) >= deadline


def test_gc_watch_records_each_collection_with_its_generation():
    import gc

    from hapbridge.realtime import GcWatch

    with GcWatch() as w:
        gc.collect()
        gc.collect(0)
    gens = [g for _, _, g in w.windows]
    assert gens[-2:] == [2, 0] and w.counts[2] >= 1 and w.counts[0] >= 1
    assert all(end >= start for start, end, _ in w.windows)
    assert w.summary()["pause_ms_max"] >= 0
    n = len(w.windows)
    gc.collect()  # after the context: not recorded
    assert len(w.windows) == n
