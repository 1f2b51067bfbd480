"""The 2-DOF master-arm double of chapter 7 in the contract suite, on a fake clock."""

from hapbridge.drivers import registry
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.tests.contract.harness import DeviceFactory, Harness


def _make():
    clock = FakeClock()
    dev = registry.create("master-arm", {"max_force_n": 40.0}, clock=clock)
    return dev, Harness(advance=clock.advance, disconnect=dev.disconnect)


FACTORIES = [DeviceFactory("master-arm", _make)]
