"""One contract suite for every device and double (STYLE habit 4).

Devices join by adding a ``factories_*.py`` module next to this file.
"""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np
import pytest

from hapbridge.drivers.base import DeviceState
from hapbridge.errors import DeviceCommandError, DeviceError, DeviceIOError, DeviceStateError


def _factories():
    here = pathlib.Path(__file__).parent
    out = []
    for path in sorted(here.glob("factories_*.py")):
        spec = importlib.util.spec_from_file_location(f"contract_{path.stem}", path, submodule_search_locations=None)
        module = importlib.util.module_from_spec(spec)
        module.__package__ = "tests.contract"
        spec.loader.exec_module(module)
        for f in module.FACTORIES:
            out.append(pytest.param(f, id=f.name, marks=f.marks))
    return out


@pytest.fixture(params=_factories())
def device(request):
    dev, harness = request.param.make()
    try:
        yield dev, harness
    finally:
        dev.close()
        harness.cleanup()


def _run(dev, harness, n, force=None):
    samples = []
    for _ in range(n):
        samples.append(dev.read())
        if force is not None and dev.is_active:
            dev.command_force(force)
        harness.advance(harness.period_s)
    return samples


def test_lifecycle_and_idempotent_close(device):
    dev, harness = device
    assert dev.state is DeviceState.CLOSED
    with pytest.raises(DeviceStateError):
        dev.read()
    dev.open()
    assert dev.state is DeviceState.CONFIGURED
    with pytest.raises(DeviceStateError):
        dev.open()
    dev.activate()
    assert dev.state is DeviceState.ACTIVE
    dev.deactivate()
    assert dev.state is DeviceState.CONFIGURED
    dev.close()
    dev.close()
    assert dev.state is DeviceState.CLOSED


def test_commands_refused_unless_active(device):
    dev, harness = device
    zero = np.zeros(dev.spec.actuated_dof)
    with pytest.raises(DeviceStateError):
        dev.command_force(zero)
    dev.open()
    with pytest.raises(DeviceStateError):
        dev.command_force(zero)
    dev.activate()
    assert dev.command_force(zero).clamped is False
    dev.deactivate()
    with pytest.raises(DeviceStateError):
        dev.command_force(zero)
    np.testing.assert_array_equal(dev.last_force_n, zero)


def test_clamping_is_reported(device):
    dev, harness = device
    if dev.spec.actuated_dof == 0:
        pytest.skip("a sensor has no actuators to clamp")
    dev.open()
    dev.activate()
    f = np.zeros(dev.spec.actuated_dof)
    f[0] = 10.0 * dev.spec.max_force_n
    res = dev.command_force(f)
    assert res.clamped
    assert np.linalg.norm(res.applied_n) == pytest.approx(dev.spec.max_force_n)
    assert res.applied_n[0] > 0  # direction kept
    small = np.full(dev.spec.actuated_dof, 0.1 * dev.spec.max_force_n / dev.spec.actuated_dof)
    res = dev.command_force(small)
    assert not res.clamped
    np.testing.assert_allclose(res.applied_n, small)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_commands_refused(device, bad):
    dev, harness = device
    dev.open()
    dev.activate()
    f = np.zeros(dev.spec.actuated_dof)
    if dev.spec.actuated_dof:
        f[0] = bad
    else:
        f = np.array([bad])
    before = dev.last_force_n.copy()
    with pytest.raises(DeviceCommandError):
        dev.command_force(f)
    np.testing.assert_array_equal(dev.last_force_n, before)


def test_timestamps_and_sequence_monotonic(device):
    dev, harness = device
    dev.open()
    dev.activate()
    samples = _run(dev, harness, 50, force=np.zeros(dev.spec.actuated_dof))
    ts = [s.timestamp_ns for s in samples]
    seq = [s.seq for s in samples]
    assert all(b >= a for a, b in zip(ts, ts[1:]))
    assert ts[-1] > ts[0]
    assert all(b > a for a, b in zip(seq, seq[1:]))
    for s in samples:
        assert s.position_m.shape == (dev.spec.sensed_dof,)
        assert s.is_finite()
        if dev.spec.has_force_sensor:
            assert s.force_n is not None


def test_disconnect_gives_typed_error_and_safe_state(device):
    dev, harness = device
    dev.open()
    dev.activate()
    push = np.zeros(dev.spec.actuated_dof)
    if dev.spec.actuated_dof:
        push[0] = 0.5 * dev.spec.max_force_n
    _run(dev, harness, 5, force=push)
    harness.disconnect()
    err = None
    for _ in range(20):  # "within a few periods"
        try:
            dev.read()
            if dev.spec.actuated_dof:
                dev.command_force(np.zeros(dev.spec.actuated_dof))
        except DeviceError as exc:
            err = exc
            break
        harness.advance(harness.period_s)
    assert isinstance(err, DeviceIOError), f"expected a DeviceIOError, got {err!r}"
    dev.close()  # must not raise and must leave zero force behind
    assert dev.state is DeviceState.CLOSED
    np.testing.assert_array_equal(dev.last_force_n, np.zeros(dev.spec.actuated_dof))


def test_reopen_works(device):
    dev, harness = device
    dev.open()
    dev.activate()
    _run(dev, harness, 3, force=np.zeros(dev.spec.actuated_dof))
    dev.close()
    dev.open()
    dev.activate()
    s = _run(dev, harness, 3, force=np.zeros(dev.spec.actuated_dof))
    assert s[-1].is_finite()
    dev.close()
