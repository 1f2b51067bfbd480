"""The point-mass double's composed period map agrees with its sub-step loop."""

import numpy as np
import pytest

from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.models import FreeSpace, Ramp, Sine, SpringDamperOperator, Step, Wall
from hapbridge.sim_devices.point_mass import PointMassDevice


def _externals():
    return [
        SpringDamperOperator(75.0, 50.0, Sine(1.0, 1.0)),
        Wall(0.04, 30000.0, 0.0),
        Wall(0.01, 300.0, 5.0),
        FreeSpace(),
        SpringDamperOperator(40.0, 20.0, Ramp(0.05)),
        SpringDamperOperator(40.0, 20.0, Step(0.02, 0.40053)),
    ]


def _devices(clock, composed: bool, dof: int = 1):
    masses = [0.1, 0.5, 0.5, 0.2, 0.3, 0.3]
    devs = [PointMassDevice(dof=dof, mass_kg=m, external=e, substeps=10, friction_ns_per_m=0.3, clock=clock)
            for m, e in zip(masses, _externals())]
    for d in devs:
        d.open()
        d.activate()
        if not composed:
            d._plan_cache = None        # no linear form: every period sub-step by sub-step
    return devs


@pytest.mark.parametrize("dof", [1, 3])
def test_the_composed_period_equals_the_substep_loop(dof):
    """The same drive through the device interface, once with the composed maps and once
    sub-step by sub-step: the positions agree to 1e-9 m over 3 s, through wall contacts, the
    ramp and the step of the reference inside a period."""
    dt, steps = 0.001, 3000
    clock = FakeClock()
    fast, slow = _devices(clock, True, dof), _devices(clock, False, dof)
    x_fast = np.zeros((steps, len(fast), dof))
    x_slow = np.zeros_like(x_fast)
    for k in range(steps):
        target = 0.06 * np.sin(0.003 * k) + 0.02
        for devs, out in ((fast, x_fast), (slow, x_slow)):
            samples = [d.read() for d in devs]
            for i, (d, smp) in enumerate(zip(devs, samples)):
                out[k, i] = smp.position_m
                x, v = smp.position_m, smp.velocity_m_s
                u = -2.0 * v if i in (0, 3, 4, 5) else 370.0 * (target - x) - 2.5 * v   # slaves into their walls
                d.command_force(u)
        clock.advance(dt)
    np.testing.assert_allclose(x_fast, x_slow, rtol=0, atol=1e-9)
    assert x_slow[:, 1, 0].max() > 0.04 + 1e-4            # the wall was touched: both paths ran
    assert all(d.substep_loops == steps - 1 for d in slow)     # every period after the first reading
    assert fast[0].substep_loops == 0 and fast[3].substep_loops == 0      # operator, free: always composed
    assert 0 < fast[1].substep_loops < steps                               # the wall: only near contact
    assert fast[5].substep_loops == 0                                      # a step is summed, not stepped


def test_a_period_off_the_nominal_length_is_stepped():
    """A real clock's jitter (a period of 1.0003 ms): the sub-step loop, the same motion."""
    clock = FakeClock()
    dev = PointMassDevice(mass_kg=0.1, external=SpringDamperOperator(75.0, 50.0, Sine(0.1, 2.0)), clock=clock)
    dev.open()
    dev.activate()
    for _ in range(100):
        clock.advance_ns(1_000_300)
        dev.read()
    assert dev.substep_loops == 100
    assert 0.0 < abs(float(dev.read().position_m[0])) < 0.1


def test_the_velocity_estimate_is_the_filtered_difference_of_the_positions():
    """``velocity_filter_rad_per_s``: v[k] = v[k-1] + a ((x[k] - x[k-1]) / dt - v[k-1]),
    a = 1 - exp(-w_c dt), the first reading 0."""
    import math

    clock = FakeClock()
    ext = SpringDamperOperator(75.0, 50.0, Sine(0.05, 3.0))
    est = PointMassDevice(mass_kg=0.1, external=ext, velocity_filter_rad_per_s=3.0, clock=clock)
    est.open()
    est.activate()
    a, v, x_prev = 1.0 - math.exp(-3.0 * 0.001), 0.0, None
    for k in range(500):
        smp = est.read()
        x = float(smp.position_m[0])
        if x_prev is not None:
            v += a * ((x - x_prev) / 0.001 - v)
        x_prev = x
        assert float(smp.velocity_m_s[0]) == pytest.approx(v, rel=1e-9, abs=1e-15)
        est.command_force([0.0])
        clock.advance(0.001)
    assert abs(v) > 1e-4                                    # it moved
