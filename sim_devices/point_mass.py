"""A point-mass haptic device double (1 to 3 DOF).

Physics, per axis, with the actuator force ``u`` held over the control period
(zero-order hold) and an external model (operator hand or environment)::

    m a = u + f_ext(t, x, v) - c v

integrated by semi-implicit (symplectic) Euler in ``substeps`` sub-steps per
nominal period, so that a 30 kN/m wall on 0.1 kg (omega*dt ~ 0.55 at 1 kHz)
stays well resolved (omega*h ~ 0.055 with 10 sub-steps).

Time comes from a clock (``perf_counter_ns`` by default, a
:class:`~hapbridge.sim_devices.clock.FakeClock` in simulations and tests): each
``read()`` or ``command_force()`` first integrates the plant up to the clock's
present, so the double runs in real time inside a daemon and in virtual time in
the scenario runner, with the same code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..drivers.base import Clock, DeviceSpec, HapticDevice, Sample, Status, monotonic_ns
from ..drivers.errors import ConfigError, DeviceDisconnectedError
from .models import FreeSpace, ForceModel, make_environment, make_operator

# Beyond this gap between two calls the plant is not integrated step by step
# (a stalled process); it jumps, holding its state, and counts the event.
_MAX_CATCH_UP_S = 0.5


class PointMassDevice(HapticDevice):
    """Point-mass double implementing :class:`HapticDevice`.

    Parameters
    ----------
    dof : int
        1, 2 or 3 translational DOF (sensed and actuated).
    mass_kg : float
    friction_ns_per_m : float
        Viscous friction ``c``.
    max_force_n : float
        Spec limit used by the force clamp.
    nominal_rate_hz : float
        Control rate the sub-steps are sized for.
    substeps : int
        Sub-steps per nominal period.
    initial_position_m : float or sequence
    external : ForceModel, optional
        Operator or environment acting on the end-effector.
    force_sensor : bool
        When true, samples carry ``external.contact_force`` as measured force.
    clock : Clock, optional
    """

    type_name = "point-mass"

    def __init__(
        self,
        dof: int = 1,
        mass_kg: float = 0.1,
        friction_ns_per_m: float = 0.0,
        max_force_n: float = 1000.0,
        nominal_rate_hz: float = 1000.0,
        substeps: int = 10,
        initial_position_m: float | list[float] = 0.0,
        external: ForceModel | None = None,
        force_sensor: bool = False,
        workspace_radius_m: float = 10.0,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        if dof not in (1, 2, 3):
            raise ConfigError("device.dof", dof, "must be 1, 2 or 3")
        if not (mass_kg > 0 and math.isfinite(mass_kg)):
            raise ConfigError("device.mass_kg", mass_kg, "must be finite and > 0")
        if not (friction_ns_per_m >= 0 and math.isfinite(friction_ns_per_m)):
            raise ConfigError("device.friction_ns_per_m", friction_ns_per_m, "must be finite and >= 0")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ConfigError("device.substeps", substeps, "must be an integer >= 1")
        if not (nominal_rate_hz > 0 and math.isfinite(nominal_rate_hz)):
            raise ConfigError("device.nominal_rate_hz", nominal_rate_hz, "must be finite and > 0")
        self.spec = DeviceSpec(
            model="point-mass", manufacturer="hapbridge (simulated)", sensed_dof=dof, actuated_dof=dof,
            max_force_n=float(max_force_n), max_stiffness_n_per_m=1e6, max_damping_ns_per_m=1e4,
            workspace_radius_m=float(workspace_radius_m), nominal_rate_hz=float(nominal_rate_hz),
            has_force_sensor=bool(force_sensor),
        )
        self.mass_kg = float(mass_kg)
        self.friction = float(friction_ns_per_m)
        self.h_s = 1.0 / (nominal_rate_hz * substeps)
        self.external: ForceModel = external if external is not None else FreeSpace()
        self.clock: Clock = clock or monotonic_ns
        x0 = np.zeros(dof)
        x0[:] = initial_position_m
        self._x0 = x0
        self.x = x0.copy()
        self.v = np.zeros(dof)
        self._u = np.zeros(dof)
        self._t_ns = 0
        self._t0_ns = 0
        self._connected = True
        self.catch_up_skips = 0

    @classmethod
    def from_config(cls, options: Mapping[str, Any], *, clock: Clock | None = None, base_dir: Path | None = None) -> "PointMassDevice":
        """Build from a config table; ``operator`` and ``environment`` are
        sub-tables (see :mod:`hapbridge.sim_devices.models`)."""
        opts = dict(options)
        external = None
        if "operator" in opts and "environment" in opts:
            raise ConfigError("device.operator", opts["operator"], "a double has either an operator or an environment, not both")
        if "operator" in opts:
            external = make_operator(opts.pop("operator"), base_dir=base_dir, key="device.operator")
        elif "environment" in opts:
            external = make_environment(opts.pop("environment"), key="device.environment")
        dev = super().from_config(opts, clock=clock)
        if external is not None:
            dev.external = external
        return dev

    # --- fault injection (what unplugging the device would do) --------------

    def disconnect(self) -> None:
        """Simulate an unplugged device: every later call raises."""
        self._connected = False

    def _check(self) -> None:
        if not self._connected:
            raise DeviceDisconnectedError("point-mass double disconnected")

    # --- physics ----------------------------------------------------------------

    def _advance(self) -> None:
        now = self.clock()
        dt = (now - self._t_ns) * 1e-9
        if dt <= 0.0:
            return
        if dt > _MAX_CATCH_UP_S:
            self.catch_up_skips += 1
            self._t_ns = now
            return
        n = max(1, int(round(dt / self.h_s)))
        h = dt / n
        m, c, u, x, v = self.mass_kg, self.friction, self._u, self.x, self.v
        t = (self._t_ns - self._t0_ns) * 1e-9
        ext = self.external
        for _ in range(n):
            a = (u + ext.force(t, x, v) - c * v) / m
            v = v + h * a
            x = x + h * v
            t += h
        self.x, self.v = x, v
        self._t_ns = now

    def time_s(self) -> float:
        """Plant time since open (s)."""
        return (self._t_ns - self._t0_ns) * 1e-9

    # --- hooks ------------------------------------------------------------------

    def _open(self) -> None:
        self._connected = True
        self._t0_ns = self._t_ns = self.clock()
        self.x = self._x0.copy()
        self.v = np.zeros_like(self._x0)
        self._u = np.zeros_like(self._x0)

    def _close(self) -> None:
        self._u = np.zeros_like(self._x0)

    def _read(self) -> Sample:
        self._check()
        self._advance()
        force = None
        if self.spec.has_force_sensor:
            force = np.asarray(self.external.contact_force(self.time_s(), self.x, self.v), dtype=float)
        return Sample(
            timestamp_ns=self._t_ns, seq=self._next_seq(), position_m=self.x.copy(), velocity_m_s=self.v.copy(),
            force_n=force, status=Status.SIMULATED,
        )

    def _apply_force(self, force_n: np.ndarray) -> None:
        if self._connected:
            self._advance()
            self._u = np.array(force_n, dtype=float)
        else:
            self._u = np.zeros_like(self._x0)
            raise DeviceDisconnectedError("point-mass double disconnected")
