"""A point-mass haptic device double (1 to 3 DOF).

Physics, per axis, with the actuator force ``u`` held over the control period
(zero-order hold) and an external model (operator hand or environment)::

    m a = u + f_ext(t, x, v) - c v

integrated by semi-implicit (symplectic) Euler in ``substeps`` sub-steps per
nominal period, so that a 30 kN/m wall on 0.1 kg (omega*dt ~ 0.55 at 1 kHz)
stays well resolved (omega*h ~ 0.055 with 10 sub-steps).

Where the sub-step map is linear it is applied in composed form, once per
period: ``[x, v] <- M [x, v] + N u + R(t)`` with ``M = A^n``, ``N`` and the
operator's reference term ``R`` summed over the sub-steps (for the models' own
sine and ramp references in closed form), exact up to floating-point
rounding. That is the case for free space and a spring-damper operator on
every axis, and for a wall while the whole period provably stays clear of it
(both ends clear, no forward turn-around inside: the positions are monotone
otherwise); a period that starts, ends or may peak in contact, a reference of
another kind at a step, any other external model, a period of another length
than the nominal one (a real clock's jitter) or before activation run the
sub-steps one by one (counted in :attr:`PointMassDevice.substep_loops`).

Time comes from a clock (``perf_counter_ns`` by default, a
:class:`~hapbridge.sim_devices.clock.FakeClock` in simulations and tests): each
``read()`` or ``command_force()`` first integrates the plant up to the clock's
present, so the double runs in real time inside a daemon and in virtual time in
the scenario runner, with the same code. The operator's or environment's own
time (a hand's reference ``x_h(t)``) starts when the device is activated: a
site opens its devices before it waits for its peer, and the simulated hand
waits with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.control.filters import low_pass_coefficient
from hapbridge.drivers.base import Clock, DeviceSpec, HapticDevice, Sample, Status, monotonic_ns
from hapbridge.errors import ConfigError, DeviceDisconnectedError
from hapbridge.sim_devices.clock import catch_up
from hapbridge.sim_devices.models import (
    ForceModel,
    FreeSpace,
    Ramp,
    Sine,
    SpringDamperOperator,
    Step,
    Trace,
    Wall,
    make_environment,
    make_operator,
)
from hapbridge.validate import check_boolean, check_integer, check_number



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
    velocity_filter_rad_per_s : float
        0: samples carry the true velocity. ``w_c > 0``: the velocity a driver would
        estimate, the backward difference of the positions between two readings through
        ``w_c / (s + w_c)`` (:func:`~hapbridge.control.filters.low_pass_coefficient` for
        the time between them; the first reading gives 0), as the thesis' experiments
        (section 3.3.2) and the Falcon driver do.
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
        velocity_filter_rad_per_s: float = 0.0,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        if dof not in (1, 2, 3):
            raise ConfigError("device.dof", dof, "must be 1, 2 or 3")
        check_number("device.mass_kg", mass_kg, positive=True)
        check_number("device.friction_ns_per_m", friction_ns_per_m, nonneg=True)
        check_integer("device.substeps", substeps, minimum=1)
        check_number("device.nominal_rate_hz", nominal_rate_hz, positive=True)
        self.spec = DeviceSpec(
            model="point-mass", manufacturer="hapbridge (simulated)", sensed_dof=dof, actuated_dof=dof,
            max_force_n=float(max_force_n), max_stiffness_n_per_m=1e6, max_damping_ns_per_m=1e4,
            workspace_radius_m=float(workspace_radius_m), nominal_rate_hz=float(nominal_rate_hz),
            has_force_sensor=check_boolean("device.force_sensor", force_sensor),
        )
        self.mass_kg = float(mass_kg)
        self.friction = float(friction_ns_per_m)
        self.h_s = 1.0 / (nominal_rate_hz * substeps)
        self.substeps = int(substeps)
        self.external = external if external is not None else FreeSpace()
        self.clock: Clock = clock or monotonic_ns
        x0 = np.zeros(dof)
        x0[:] = initial_position_m
        self._x0 = x0
        self._xs, self._vs, self._us = x0.tolist(), [0.0] * dof, [0.0] * dof   # the state in plain floats
        self._t_ns = 0
        self._t0_ns = 0
        self._live = False
        self._connected = True
        self.catch_up_skips = 0
        self.substep_loops = 0
        """Periods integrated sub-step by sub-step (contact, a reference with no closed form, jitter)."""
        self.velocity_filter_rad_per_s = check_number("device.velocity_filter_rad_per_s", velocity_filter_rad_per_s,
                                                      nonneg=True)
        self._vf: tuple[int, np.ndarray, np.ndarray] | None = None   # (time, position, filtered velocity)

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
        n, h = catch_up(now, self._t_ns, self.h_s)
        if n <= 0:
            if n < 0:
                self.catch_up_skips += 1
                self._t_ns = now
            return
        live = self._live
        t = (self._t_ns - self._t0_ns) * 1e-9 if live else 0.0
        # plain floats, axis by axis, in place: a numpy expression on a 1-3 element array costs ~1 us
        x, v, u = self._xs, self._vs, self._us
        plans = self._plans if live and n == self.substeps and abs(h - self.h_s) <= 1e-9 * self.h_s else None
        if plans is None:
            self.substep_loops += 1
            for i in range(len(x)):
                x[i], v[i] = self._substeps(i, n, h, t, h if live else 0.0, x[i], v[i], u[i])
        else:
            looped = False
            for i, plan in enumerate(plans):
                xi, vi, ui = x[i], v[i], u[i]
                m00, m01, m10, m11, n0, n1, ref, wall = plan
                xn = m00 * xi + m01 * vi + n0 * ui
                vn = m10 * xi + m11 * vi + n1 * ui
                if ref:
                    r0, r1 = ref(t)
                    xn += r0
                    vn += r1
                if ref is False or (wall is not None and (xi > wall or xn > wall or (vi > 0.0 and vn < 0.0))):
                    xn, vn = self._substeps(i, n, h, t, h, xi, vi, ui)      # in or near contact, or no form
                    looped = True
                x[i], v[i] = xn, vn
            self.substep_loops += looped
        self._t_ns = now

    def _substeps(self, i: int, n: int, h: float, t: float, th: float, x: float, v: float, u: float
                  ) -> tuple[float, float]:
        """Axis ``i`` through ``n`` sub-steps of ``h`` from time ``t`` (advancing by ``th`` each)."""
        m, c, ext = self.mass_kg, self.friction, self._external
        if type(ext) is Wall and i == ext.axis:       # the same sums as Wall.axis_force, inline
            xw, kw, bw = ext.x_w, ext.k, ext.b
            for _ in range(n):
                f = 0.0
                pen = x - xw
                if pen > 0.0:
                    f = kw * pen + bw * v
                    if f < 0.0:
                        f = 0.0
                v = v + h * ((u - f - c * v) / m)
                x = x + h * v
            return x, v
        force = ext.axis_force
        for _ in range(n):
            v = v + h * ((u + force(t, i, x, v) - c * v) / m)
            x = x + h * v
            t += th
        return x, v

    @property
    def x(self) -> np.ndarray:
        """Position now (m), shape (dof,)."""
        return np.array(self._xs)

    @property
    def v(self) -> np.ndarray:
        """Velocity now (m/s), shape (dof,)."""
        return np.array(self._vs)

    @property
    def external(self) -> ForceModel:
        """The operator or environment acting on the end-effector."""
        return self._external

    @external.setter
    def external(self, model: ForceModel) -> None:
        self._external = model
        self._plan_cache: list[tuple] | None | bool = False   # built on first use, for this model

    @property
    def _plans(self) -> list[tuple] | None:
        """Per axis, the composed map of one nominal period (built on first use), or None where
        the external model has no linear form (:meth:`_advance` then steps every sub-step)."""
        if self._plan_cache is False:
            self._plan_cache = _period_plans(self._external, len(self._x0), self.mass_kg, self.friction, self.h_s,
                                             self.substeps)
        return self._plan_cache

    def time_s(self) -> float:
        """The operator's and environment's time (s): since activation, 0 before."""
        return (self._t_ns - self._t0_ns) * 1e-9 if self._live else 0.0

    # --- hooks ------------------------------------------------------------------

    def _open(self) -> None:
        self._connected = True
        self._t0_ns = self._t_ns = self.clock()
        dof = len(self._x0)
        self._xs, self._vs, self._us = self._x0.tolist(), [0.0] * dof, [0.0] * dof
        self._vf = None

    def _activate(self) -> None:
        # the operator's or environment's time starts when the device goes live (a site
        # opens its devices before it waits for its peer; the simulated hand waits too)
        self._advance()
        self._t0_ns = self._t_ns
        self._live = True

    def _deactivate(self) -> None:
        self._advance()
        self._live = False

    def _close(self) -> None:
        self._us = [0.0] * len(self._x0)

    def _read(self) -> Sample:
        self._check()
        self._advance()
        x = np.array(self._xs)
        force = None
        if self.spec.has_force_sensor:
            ext = self._external
            if type(ext) is Wall:
                f = [0.0] * len(self._xs)
                f[ext.axis] = ext.normal_force(self._xs[ext.axis], self._vs[ext.axis])
                force = np.array(f)
            else:
                force = np.asarray(ext.contact_force(self.time_s(), x, np.array(self._vs)), dtype=float)
        return Sample(
            timestamp_ns=self._t_ns, seq=self._next_seq(), position_m=x,
            velocity_m_s=np.array(self._vs) if self.velocity_filter_rad_per_s <= 0.0 else self._estimated_velocity(x),
            force_n=force, status=Status.SIMULATED,
        )

    def _estimated_velocity(self, x: np.ndarray) -> np.ndarray:
        """The filtered difference of the positions (see ``velocity_filter_rad_per_s``)."""
        t = self._t_ns
        if self._vf is None:
            self._vf = (t, x.copy(), np.zeros_like(x))
        elif t > self._vf[0]:
            t0, x0, v = self._vf
            dt_s = (t - t0) * 1e-9
            a = low_pass_coefficient(self.velocity_filter_rad_per_s, dt_s)
            self._vf = (t, x.copy(), v + a * ((x - x0) / dt_s - v))
        return self._vf[2].copy()

    def _apply_force(self, force_n: np.ndarray) -> None:
        if self._connected:
            if self.clock() != self._t_ns:       # (a read this period has integrated up to now already)
                self._advance()
            self._us = force_n.tolist()
        else:
            self._us = [0.0] * len(self._x0)
            raise DeviceDisconnectedError("point-mass double disconnected")


def _period_plans(ext, dof: int, m: float, c: float, h: float, n: int) -> list[tuple] | None:
    """The composed form of one period of ``n`` sub-steps of ``h`` for each axis: ``(M00, M01,
    M10, M11, N0, N1, ref, wall)`` with ``ref(t) -> (r0, r1)`` (None: no reference term; False:
    none in closed form, step it) and ``wall`` the wall's position on its axis (None elsewhere);
    None for an external model without a linear form."""
    if isinstance(ext, FreeSpace):
        lin = [(0.0, 0.0, None, None)] * dof
    elif isinstance(ext, SpringDamperOperator):
        lin = [(ext.k, ext.b, ext.reference if a == ext.axis else None, None) for a in range(dof)]
    elif isinstance(ext, Wall):
        lin = [(0.0, 0.0, None, ext.x_w if a == ext.axis else None) for a in range(dof)]
    else:
        return None
    plans = []
    for k_lin, b_lin, reference, wall in lin:
        a11 = 1.0 - h * (b_lin + c) / m
        a = np.array([[1.0 - h * h * k_lin / m, h * a11], [-h * k_lin / m, a11]])
        g = np.array([h * h / m, h / m])
        mm = np.eye(2)
        gs = np.zeros((n, 2))           # row s: A^(n-1-s) g, the weight of sub-step s's input
        for s_ in range(n - 1, -1, -1):
            gs[s_] = mm @ g
            mm = a @ mm
        nu = gs.sum(axis=0)
        ref = None if reference is None else _reference_term(reference, gs * k_lin, h)
        plans.append((float(mm[0, 0]), float(mm[0, 1]), float(mm[1, 0]), float(mm[1, 1]), float(nu[0]), float(nu[1]),
                      ref, wall))
    return plans


def _reference_term(reference, gk: np.ndarray, h: float):
    """``t -> sum_s gk[s] * x_h(t + s h)`` (the reference's share of one period): closed forms for
    :class:`Sine` and :class:`Ramp` (two or no trigonometric calls), a sum over the sub-steps for a
    :class:`Step` or a :class:`Trace`; False for any other reference (the period is stepped)."""
    s = np.arange(gk.shape[0]) * h
    if isinstance(reference, Sine):
        w, amp = reference.omega_rad_per_s, reference.amplitude_m
        cs = amp * (gk * np.cos(w * s)[:, None]).sum(axis=0)
        sn = amp * (gk * np.sin(w * s)[:, None]).sum(axis=0)
        c0, c1, s0, s1 = float(cs[0]), float(cs[1]), float(sn[0]), float(sn[1])

        def sine(t: float) -> tuple[float, float]:
            a, b = math.sin(w * t), math.cos(w * t)
            return c0 * a + s0 * b, c1 * a + s1 * b

        return sine
    if isinstance(reference, Ramp):
        k = reference.slope_m_per_s
        g0, g1 = (float(x) for x in k * gk.sum(axis=0))
        d0, d1 = (float(x) for x in k * (gk * s[:, None]).sum(axis=0))
        return lambda t: (g0 * t + d0, g1 * t + d1)
    if isinstance(reference, (Step, Trace)):
        rows = [(float(a), float(b), float(ds)) for (a, b), ds in zip(gk, s)]

        def summed(t: float) -> tuple[float, float]:
            r0 = r1 = 0.0
            for a, b, ds in rows:
                xh = reference(t + ds)
                r0 += a * xh
                r1 += b * xh
            return r0, r1

        return summed
    return False
