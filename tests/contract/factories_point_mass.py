"""The point-mass double in the contract suite, on a fake clock."""

from hapbridge.drivers import registry
from hapbridge.sim_devices.clock import FakeClock

from .harness import DeviceFactory, Harness


def _make():
    clock = FakeClock()
    dev = registry.create(
        "point-mass",
        {"dof": 3, "mass_kg": 0.1, "max_force_n": 5.0, "friction_ns_per_m": 0.5,
         "environment": {"kind": "wall", "position_m": 0.02, "stiffness_n_per_m": 3000.0}, "force_sensor": True},
        clock=clock,
    )
    return dev, Harness(advance=clock.advance, disconnect=dev.disconnect)


FACTORIES = [DeviceFactory("point-mass", _make)]
