"""The loop on a fake clock (deadlines, overruns) and the safety supervisor in loop periods."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.bridge.config import SafetyConfig
from hapbridge.bridge.runtime.rt_loop import RtLoop
from hapbridge.bridge.runtime.safety import Ramp, SafetySupervisor, limit_for
from hapbridge.sim_devices.clock import FakeClock

P = 1_000_000


def _sup(n: int, *, watchdog_ms: float, ramp_ms: float, recover_samples: int = 50, period_ns=None) -> SafetySupervisor:
    """A supervisor with these ``[safety]`` settings (the others: the config's defaults)."""
    return SafetySupervisor(n, SafetyConfig(watchdog_ms=watchdog_ms, ramp_ms=ramp_ms, recover_samples=recover_samples),
                            eps=1.0, period_ns=period_ns)


def _loop(clock, work_ns, n):
    starts = []

    def step(now, late):
        clock.advance_ns(work_ns(len(starts)))
        starts.append(now)

    loop = RtLoop(P, step, clock=clock, wait=clock.sleep_until, max_steps=n)
    return loop, starts


def test_steps_start_on_absolute_deadlines():
    clock = FakeClock(5_000)
    loop, starts = _loop(clock, lambda k: 300_000 + (k % 7) * 50_000, 100)
    st_ = loop.run()
    assert st_.steps == 100 and st_.overruns == 0
    assert starts == [5_000 + k * P for k in range(100)]  # no drift from the varying work
    assert st_.period_error_us["max"] == 0.0


def test_overrun_is_counted_and_missed_deadlines_are_skipped_not_burst():
    clock = FakeClock(0)
    # step 10 takes 3.5 periods
    loop, starts = _loop(clock, lambda k: 3_500_000 if k == 10 else 100_000, 20)
    st_ = loop.run()
    assert st_.overruns == 1
    assert st_.skipped_deadlines == 2
    # after the long step the loop starts late once, then is back on the grid of the original t0
    assert starts[11] == 10 * P + 3_500_000
    assert starts[12] == 14 * P + 0 * P or starts[12] % P == 0
    assert all(s % P == 0 for s in starts[12:])
    assert np.all(np.diff(starts[12:]) == P)
    assert st_.period_error_us["max"] == pytest.approx(2500.0)


def test_a_step_late_by_less_than_a_period_is_not_an_overrun():
    clock = FakeClock(0)
    loop, starts = _loop(clock, lambda k: 1_500_000 if k == 3 else 10_000, 10)
    st_ = loop.run()
    assert st_.overruns == 0
    assert starts[4] == 4 * P + 500_000 and starts[5] == 5 * P


def _minor_faults() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def test_the_loops_rings_never_page_fault_when_they_fill():
    """The lateness ring and the delay rings are written once when made, so the loop
    never meets a page fault in them (np.zeros alone maps their ~22 MB page by page
    as the loop first reaches each one: ~1 fault per 4 KiB, ~2 MB a minute at 1 kHz)."""
    from hapbridge.bridge.runtime import rt_loop
    from hapbridge.bridge.runtime.receiver import DELAY_RING
    from hapbridge.bridge.runtime.stats import Ring

    ring = Ring(DELAY_RING)
    clock = FakeClock(0)
    loop = RtLoop(P, lambda now, late: None, clock=clock, wait=clock.sleep_until, max_steps=8)
    n_pages = (DELAY_RING * 8 + rt_loop._RING * 8) // 4096
    before = _minor_faults()
    for k in range(DELAY_RING):
        ring.append(float(k))
    loop.lateness_ns[:] = 7  # every slot, as a run of ~17 min would
    faults = _minor_faults() - before
    assert faults < n_pages // 20, (faults, n_pages)
    assert ring.values()[-1] == DELAY_RING - 1 and loop.lateness_ns[-1] == 7


def test_stop_event_ends_the_loop():
    clock = FakeClock(0)
    box = {"k": 0}

    def step(now, late):
        if box["k"] == 4:
            box["loop"].stop()
        box["k"] += 1

    loop = RtLoop(P, step, clock=clock, wait=clock.sleep_until)
    box["loop"] = loop
    assert loop.run().steps == 5


@settings(max_examples=60, deadline=None)
@given(targets=st.lists(st.sampled_from([0.0, 1.0]), min_size=1, max_size=40),
       dts=st.lists(st.integers(min_value=1, max_value=5 * P), min_size=40, max_size=40))
def test_ramp_never_steps(targets, dts):
    r = Ramp(20 * P, 0.0)
    t = 0
    prev = r.update(t)
    for i, dt in enumerate(dts):
        r.target = targets[i % len(targets)]
        t += dt
        v = r.update(t)
        assert 0.0 <= v <= 1.0
        assert abs(v - prev) <= dt / (20 * P) + 1e-12
        prev = v


def test_watchdog_trips_in_the_first_period_past_the_timeout():
    sup = _sup(1, watchdog_ms=100, ramp_ms=20)
    t = 0
    for k in range(50):  # fresh samples every period
        sup.remote_fresh(t)
        sup.update(t)
        t += P
    last = t - P
    trip_t = None
    while trip_t is None and t < last + 200 * P:
        sup.update(t)
        if sup.watchdog_trips:
            trip_t = t
        t += P
    assert trip_t is not None
    assert last + 100 * P < trip_t <= last + 101 * P
    # ramps to zero in ramp_ns, then recovers on fresh samples with a ramp-in
    for _ in range(25):
        g = sup.update(t)
        t += P
    assert g == 0.0
    sup.remote_fresh(t)
    assert sup.update(t) == 0.0  # the ramp-in starts now ...
    sup.remote_fresh(t + P)
    g1 = sup.update(t + P)  # ... and rises by one period's worth per period
    assert g1 == pytest.approx(P / (20 * P))
    assert [e[1] for e in sup.events] == ["watchdog_trip", "watchdog_recover"]


def test_no_trip_before_the_first_sample_but_safe():
    sup = _sup(1, watchdog_ms=10, ramp_ms=1)
    for k in range(100):
        assert sup.update(k * P) == 0.0
    assert sup.watchdog_trips == 0 and sup.safe


def test_peer_goodbye_is_not_counted_as_a_watchdog_trip():
    sup = _sup(1, watchdog_ms=10, ramp_ms=1)
    sup.remote_fresh(0)
    sup.update(0)
    sup.peer_left = True
    for k in range(1, 30):
        sup.update(k * P)
    assert sup.watchdog_trips == 0 and sup.safe
    assert sup.events[-1][1] == "peer_left"


def test_device_fault_and_recovery_after_good_readings():
    sup = _sup(2, watchdog_ms=10, ramp_ms=4, recover_samples=5)
    sup.device_bad(1, 0, "nan", nonfinite=True)
    assert sup.faulted == [False, True] and sup.nonfinite_inputs == 1
    gains = [sup.device_gain(1, k * P) for k in range(6)]
    assert gains == pytest.approx([1.0, 0.75, 0.5, 0.25, 0.0, 0.0])
    recovered = [sup.device_good(1, (6 + k) * P) for k in range(5)]
    assert recovered == [False] * 4 + [True]
    assert sup.device_gain(1, 12 * P) == pytest.approx(0.5)  # recovered at 10 P, ramp 4 P


def test_force_limit_is_min_of_config_and_spec_and_clamps_are_counted():
    assert limit_for(5.0, 8.5) == 5.0
    assert limit_for(12.0, 8.5) == 8.5
    from hapbridge.bridge.config import DeviceConfig
    from hapbridge.bridge.runtime.device_io import DeviceIO
    from hapbridge.sim_devices.point_mass import PointMassDevice

    dev = PointMassDevice(dof=2, max_force_n=8.5)
    dev.open()
    dev.activate()
    sup = _sup(1, watchdog_ms=1, ramp_ms=1)
    io = DeviceIO(0, DeviceConfig("d", "point-mass", 0, max_force_n=12.0, max_force_step_n=100.0), dev, sup,
                  max_position_m=1.0, max_velocity_m_s=5.0)
    assert io.limit_n == 8.5
    io.read(0)
    io.set_command(30.0)                 # beyond the limit on the channel axis: clamped, counted
    io.write(0)
    assert io.applied_n == pytest.approx(8.5) and io.clamped and sup.force_clamps == 1
    io.read(P)
    io.set_command(2.0)                  # within it: untouched, not counted
    io.write(P)
    assert io.applied_n == pytest.approx(2.0) and not io.clamped and sup.force_clamps == 1


