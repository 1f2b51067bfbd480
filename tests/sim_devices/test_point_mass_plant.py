"""The batch PointMassPlant agrees with PointMassDevice through the device interface."""

import numpy as np
import pytest

from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.models import FreeSpace, Sine, SpringDamperOperator, Wall
from hapbridge.sim_devices.point_mass import PointMassDevice, PointMassPlant


def _externals():
    return [
        SpringDamperOperator(75.0, 50.0, Sine(1.0, 1.0)),
        Wall(0.04, 30000.0, 0.0),
        Wall(0.01, 300.0, 5.0),
        FreeSpace(),
    ]


@pytest.mark.parametrize("horizon", [0, 3000])
def test_plant_matches_device(horizon):
    dt, n_sub, steps = 0.001, 10, 3000
    masses = [0.1, 0.5, 0.5, 0.2]
    exts = _externals()
    clock = FakeClock()
    devs = [PointMassDevice(dof=1, mass_kg=m, external=e, substeps=n_sub, friction_ns_per_m=0.3, clock=clock)
            for m, e in zip(masses, exts)]
    for d in devs:
        d.open()
        d.activate()
    plant = PointMassPlant(masses, _externals(), dt, n_sub, friction_ns_per_m=0.3, horizon_steps=horizon)
    x_dev = np.zeros((steps, 4))
    x_pl = np.zeros((steps, 4))
    for k in range(steps):
        samples = [d.read() for d in devs]
        xs = [float(s.position_m[0]) for s in samples]
        vs = [float(s.velocity_m_s[0]) for s in samples]
        x_dev[k] = xs
        x_pl[k] = plant.x
        # a PD drive toward a moving target, pushing the slaves into their walls
        target = 0.06 * np.sin(0.003 * k) + 0.02

        def drive(x, v):
            return [-2.0 * v[0]] + [370.0 * (target - xi) - 2.5 * vi for xi, vi in zip(x[1:], v[1:])]

        for d, ui in zip(devs, drive(xs, vs)):
            d.command_force([ui])
        plant.step(drive(plant.x, plant.v))
        clock.advance(dt)
    np.testing.assert_allclose(x_pl, x_dev, rtol=0, atol=1e-9)
    assert x_dev[:, 1].max() > 0.04 + 1e-4          # the wall was touched, so both paths ran
    assert 0 < plant.substep_loops < 2 * steps
    assert plant.contact_force(1) >= 0.0 and plant.contact_force(0) == 0.0


def test_equal_operators_share_a_reference_and_step_alone_alike():
    """Equal operators (one precomputed reference term) and a different one, in
    one plant, move exactly as each does in a plant of its own."""
    dt, n_sub, steps = 0.001, 10, 500

    def ops():
        return [SpringDamperOperator(75.0, 50.0, Sine(1.0, 1.0)), SpringDamperOperator(75.0, 50.0, Sine(1.0, 1.0)),
                SpringDamperOperator(75.0, 50.0, Sine(0.5, 2.0)), SpringDamperOperator(30.0, 50.0, Sine(1.0, 1.0))]

    masses = [0.1, 0.1, 0.1, 0.1]
    both = PointMassPlant(masses, ops(), dt, n_sub, horizon_steps=steps)
    assert both._ref[0] is both._ref[1]                      # shared, not recomputed
    assert both._ref[2] is not both._ref[0] and both._ref[3] is not both._ref[0]
    alone = [PointMassPlant([m], [e], dt, n_sub, horizon_steps=steps) for m, e in zip(masses, ops())]
    for k in range(steps):
        u = [0.3 * np.sin(0.01 * k + i) for i in range(4)]
        both.step(u)
        for i, p in enumerate(alone):
            p.step([u[i]])
        assert both.x == [p.x[0] for p in alone] and both.v == [p.v[0] for p in alone]
    assert both.x[0] != both.x[2] != both.x[3]                # the references really differ
