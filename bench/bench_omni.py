"""Omni servo-callback overhead on the libHD stub at 1 kHz.

The stub's servo pthread times every call of the driver's Python callback
(from C: the ctypes thunk, GIL acquisition, our frame of libHD calls, and back)
and counts the deadlines it missed. Phases:

- ``empty_python_callback``: a Python callback doing nothing, the floor any
  ctypes callback pays on a foreign thread (thunk, thread state, GIL);
- ``idle``: the caller runs a 1 kHz read/command loop that sleeps between
  cycles, as a site's loop does;
- ``gil_busy``: the caller computes in pure Python between cycles, holding the
  GIL; the servo thread must wait for the interpreter's switch interval
  (``sys.getswitchinterval()``, 5 ms by default) to get it, so ticks are late
  and missed. This is the limit of any Python callback on a vendor thread;
- ``gil_busy_switch_interval_200us``: the same with
  ``sys.setswitchinterval(0.0002)``, the mitigation a site can choose.

Run: ``python -m bench.run omni`` (10 s empty, 60 s idle, 2 x 10 s busy) or
``--quick`` (2 s, 5 s, 2 x 2 s). The machine's load average is saved with the
numbers: other work starves the servo thread too and shows up as missed ticks.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from hapbridge.drivers import registry
from hapbridge.errors import DeviceTimeoutError
from hapbridge.sim_devices.omni_stub.build import build
from hapbridge.sim_devices.omni_stub.control import StubControl

OUT = Path(__file__).resolve().parents[1] / "out" / "omni_stub"


def _stats_us(ns: np.ndarray) -> dict:
    if ns.size == 0:
        return {"n": 0}
    us = ns.astype(float) / 1000.0
    return {"n": int(us.size), "median_us": round(float(np.median(us)), 2),
            "p99_us": round(float(np.percentile(us, 99)), 2), "max_us": round(float(us.max()), 2)}


def _phase(dev, stub: StubControl, duration_s: float, busy: bool) -> dict:
    calls0, ticks0, missed0 = stub.callback_calls(), stub.ticks(), stub.missed_ticks()
    period_ns = 1_000_000
    t_next = time.perf_counter_ns()
    t_end = t_next + int(duration_s * 1e9)
    read_ns, cmd_ns = [], []
    k = stalls = 0
    while True:
        now = time.perf_counter_ns()
        if now >= t_end:
            break
        a = time.perf_counter_ns()
        try:
            s = dev.read()
            b = time.perf_counter_ns()
            dev.command_force([-200.0 * s.position_m[0] - 2.0 * s.velocity_m_s[0], 0.0, 0.0])  # a soft spring
            c = time.perf_counter_ns()
            read_ns.append(b - a)
            cmd_ns.append(c - b)
        except DeviceTimeoutError:  # the servo thread starved past stall_timeout_s; it recovers
            stalls += 1
        k += 1
        t_next += period_ns
        if busy:
            x = 0
            while time.perf_counter_ns() < t_next:  # Python work that holds the GIL
                x += 1
        else:
            delay = (t_next - time.perf_counter_ns()) * 1e-9
            if delay > 0:
                time.sleep(delay)
    calls = stub.callback_calls() - calls0
    durations = stub.callback_durations_ns(min(calls, 65536))
    ticks = stub.ticks() - ticks0
    return {
        "duration_s": duration_s,
        "servo_ticks": ticks,
        "servo_rate_hz": round(ticks / duration_s, 1),
        "missed_ticks": stub.missed_ticks() - missed0,
        "callback": _stats_us(durations),
        "caller_read": _stats_us(np.asarray(read_ns)),
        "caller_command_force": _stats_us(np.asarray(cmd_ns)),
        "caller_cycles": k,
        "caller_cycles_refused_as_stalled": stalls,
    }


def _empty_callback_phase(path: Path, stub: StubControl, duration_s: float) -> dict:
    """The floor: a Python callback that does nothing, on the same servo thread.

    It pays what every ctypes callback from a foreign thread pays (thunk, thread
    state created and destroyed, GIL taken and released) and nothing else.
    """
    from hapbridge.drivers.omni import libhd as hd

    lib = hd.LibHD(path)
    h = lib.hdInitDevice(None)
    fn = hd.HDSchedulerCallback(lambda _data: hd.HD_CALLBACK_CONTINUE)
    handle = lib.hdScheduleAsynchronous(fn, None, hd.HD_DEFAULT_SCHEDULER_PRIORITY)
    calls0, missed0 = stub.callback_calls(), stub.missed_ticks()
    lib.hdStartScheduler()
    try:
        time.sleep(duration_s)
    finally:
        lib.hdStopScheduler()
        lib.hdUnschedule(handle)
        lib.hdDisableDevice(h)
    calls = stub.callback_calls() - calls0
    return {"duration_s": duration_s, "missed_ticks": stub.missed_ticks() - missed0,
            "callback": _stats_us(stub.callback_durations_ns(min(calls, 65536)))}


def run(quick: bool) -> dict:
    path = build(OUT)
    stub = StubControl(path)
    stub.reset()
    stub.set_hand_force((0.3, 0.0, 0.0))
    dev = registry.create("phantom-omni", {"library_path": str(path), "stall_timeout_s": 0.5})
    load_before = round(os.getloadavg()[0], 2)  # other work on the machine shows up as missed ticks too
    idle_s, busy_s = (5.0, 2.0) if quick else (60.0, 10.0)
    print(f"   omni: idle phase {idle_s} s, GIL-busy phase {busy_s} s", flush=True)
    empty = _empty_callback_phase(path, stub, 2.0 if quick else 10.0)
    stub.reset()
    stub.set_hand_force((0.3, 0.0, 0.0))
    try:
        dev.open()
        dev.activate()
        idle = _phase(dev, stub, idle_s, busy=False)
        print(f"   idle: callback median {idle['callback'].get('median_us')} us, missed {idle['missed_ticks']}", flush=True)
        busy = _phase(dev, stub, busy_s, busy=True)
        previous = sys.getswitchinterval()
        sys.setswitchinterval(0.0002)  # what a site can do about it: hand the GIL over sooner
        try:
            busy_fast = _phase(dev, stub, busy_s, busy=True)
        finally:
            sys.setswitchinterval(previous)
    finally:
        dev.close()
        stub.reset()
    return {
        "load_average_1min_before_after": [load_before, round(os.getloadavg()[0], 2)],
        "switch_interval_s": sys.getswitchinterval(),
        "empty_python_callback": empty,
        "idle": idle,
        "gil_busy": busy,
        "gil_busy_switch_interval_200us": busy_fast,
        "limit": ("the callback needs the GIL every tick: with a sleeping caller it costs the median above; "
                  "a caller computing in Python holds the GIL up to the switch interval, so servo ticks "
                  "wait and are missed (see gil_busy)"),
    }
