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
the scenario runner, with the same code. The operator's or environment's own
time (a hand's reference ``x_h(t)``) starts when the device is activated: a
site opens its devices before it waits for its peer, and the simulated hand
waits with it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.drivers.base import Clock, DeviceSpec, HapticDevice, Sample, Status, monotonic_ns
from hapbridge.errors import ConfigError, DeviceDisconnectedError
from hapbridge.sim_devices.clock import catch_up
from hapbridge.sim_devices.models import ForceModel, FreeSpace, Ramp, Sine, Step, make_environment, make_operator
from hapbridge.validate import check_boolean, check_integer, check_number

# Reference types whose equal instances give equal samples (frozen dataclasses
# of numbers): PointMassPlant precomputes one reference term for all equal ones.
_SHAREABLE_REFERENCES = (Sine, Ramp, Step)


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
        self._live = False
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
        n, h = catch_up(now, self._t_ns, self.h_s)
        if n <= 0:
            if n < 0:
                self.catch_up_skips += 1
                self._t_ns = now
            return
        m, c = self.mass_kg, self.friction
        live = self._live
        t = (self._t_ns - self._t0_ns) * 1e-9 if live else 0.0
        th = h if live else 0.0  # the operator's time stands still until the device is activated
        # plain floats, axis by axis: a numpy expression on a 1-3 element array costs ~1 us,
        # which made this loop ~180 us of every 1 ms step (the same operations in the same order)
        force = self.external.axis_force
        x, v, u = self.x.tolist(), self.v.tolist(), self._u.tolist()
        axes = range(len(x))
        for _ in range(n):
            f = [force(t, i, x[i], v[i]) for i in axes]
            for i in axes:
                vi = v[i] + h * ((u[i] + f[i] - c * v[i]) / m)
                v[i] = vi
                x[i] = x[i] + h * vi
            t += th
        self.x, self.v = np.array(x), np.array(v)
        self._t_ns = now

    def time_s(self) -> float:
        """The operator's and environment's time (s): since activation, 0 before."""
        return (self._t_ns - self._t0_ns) * 1e-9 if self._live else 0.0

    # --- hooks ------------------------------------------------------------------

    def _open(self) -> None:
        self._connected = True
        self._t0_ns = self._t_ns = self.clock()
        self.x = self._x0.copy()
        self.v = np.zeros_like(self._x0)
        self._u = np.zeros_like(self._x0)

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


class PointMassPlant:
    """A batch of independent 1-DOF point masses with the physics of
    :class:`PointMassDevice` (axis 0), for fast all-in-one simulation.

    Each mass obeys ``m a = u + f_ext(t, x, v) - c v`` with ``u`` held over the
    control period ``dt_s`` and ``substeps`` semi-implicit Euler sub-steps of
    ``h = dt_s / substeps`` -- the same discrete map as the device. Where the
    map is linear it is applied in composed form (``A^n`` and the summed input
    terms, computed once); it is exact up to floating-point rounding:

    - an operator (:class:`~hapbridge.sim_devices.models.SpringDamperOperator`)
      is linear; its reference is sampled at every sub-step time once, up
      front, for ``horizon_steps`` control steps (later steps sample it live);
      operators with equal gains and equal references (the models' own
      ``Sine``/``Ramp``/``Step``) share one precomputed term;
    - free space is linear;
    - a :class:`~hapbridge.sim_devices.models.Wall` is linear on each side;
      the composed free map is used only when the whole step provably stays
      clear of the wall (both ends clear and no forward turn-around inside,
      the sub-step positions being monotone otherwise); any step that starts,
      ends or may peak in contact runs the sub-steps one by one.

    Parameters
    ----------
    mass_kg : sequence of float, shape (n,)
    externals : sequence of ForceModel or None, shape (n,)
    dt_s : float
        Control period (s).
    substeps : int
    friction_ns_per_m : float or sequence, shape (n,)
    x0_m : float or sequence, shape (n,)
    horizon_steps : int
        Control steps for which operator references are precomputed.

    Attributes
    ----------
    x, v : list of float, shape (n,)
        Positions (m) and velocities (m/s) now.
    k : int
        Control steps taken; time is ``k * dt_s``.
    substep_loops : int
        Steps that ran sub-step by sub-step (contact), for profiling.
    """

    def __init__(self, mass_kg, externals, dt_s: float, substeps: int = 10, *, friction_ns_per_m=0.0,
                 x0_m=0.0, horizon_steps: int = 0) -> None:
        from hapbridge.sim_devices.models import FreeSpace, SpringDamperOperator, Wall

        n = len(mass_kg)
        if len(externals) != n:
            raise ConfigError("plant.externals", len(externals), f"must give one model per mass ({n})")
        check_integer("plant.substeps", substeps, minimum=1)
        check_number("plant.dt_s", dt_s, positive=True)
        c_all = np.broadcast_to(np.asarray(friction_ns_per_m, dtype=float), (n,))
        self.n, self.dt_s, self.substeps = n, float(dt_s), substeps
        self.h_s = h = dt_s / substeps
        self.x = [float(v) for v in np.broadcast_to(np.asarray(x0_m, dtype=float), (n,))]
        self.v = [0.0] * n
        self.k = 0
        self.substep_loops = 0
        self._kind: list[str] = []
        self._params: list[tuple] = []
        self._maps: list[tuple] = []
        self._ref: list[tuple[list, list] | None] = []
        self.externals = list(externals)
        ts = None                       # sub-step times of the horizon, shared by every operator
        ref_cache: dict = {}            # identical operators share one precomputed reference term
        for i, (m, ext) in enumerate(zip(mass_kg, externals)):
            check_number("plant.mass_kg", m, positive=True)
            c = float(c_all[i])
            if ext is None or isinstance(ext, FreeSpace):
                kind, k_lin, b_lin = "free", 0.0, 0.0
            elif isinstance(ext, SpringDamperOperator):
                if ext.axis != 0:
                    raise ConfigError("plant.operator.axis", ext.axis, "the 1-DOF plant moves along axis 0")
                kind, k_lin, b_lin = "operator", ext.k, ext.b
            elif isinstance(ext, Wall):
                if ext.axis != 0:
                    raise ConfigError("plant.environment.axis", ext.axis, "the 1-DOF plant moves along axis 0")
                kind, k_lin, b_lin = "wall", 0.0, 0.0
            else:
                raise ConfigError("plant.externals", type(ext).__name__, "must be FreeSpace, SpringDamperOperator or Wall")
            self._kind.append(kind)
            self._params.append((float(m), c, ext))
            # one sub-step: [x', v'] = A [x, v] + g (u + k_lin * x_h)
            a11 = 1.0 - h * (b_lin + c) / m
            A = np.array([[1.0 - h * h * k_lin / m, h * a11], [-h * k_lin / m, a11]])
            g = np.array([h * h / m, h / m])
            M = np.eye(2)
            G = np.zeros((substeps, 2))     # row s: A^(n-1-s) g
            for s in range(substeps - 1, -1, -1):
                G[s] = M @ g
                M = A @ M
            Nu = G.sum(axis=0)
            # plain floats: numpy scalars would make every later operation slower
            self._maps.append((float(M[0, 0]), float(M[0, 1]), float(M[1, 0]), float(M[1, 1]),
                               float(Nu[0]), float(Nu[1]), G * k_lin))
            ref = None
            if kind == "operator" and horizon_steps > 0:
                gk = G * k_lin
                # the model's own references are frozen dataclasses of numbers (equal
                # ones give equal samples); any other reference is keyed by identity
                rkey = ext.reference if isinstance(ext.reference, _SHAREABLE_REFERENCES) else id(ext.reference)
                key = (rkey, gk.tobytes())
                ref = ref_cache.get(key)
                if ref is None:
                    if ts is None:
                        ts = (np.arange(horizon_steps)[:, None] * substeps + np.arange(substeps)[None, :]) * h
                    xh = _reference_values(ext.reference, ts)
                    r = xh @ gk                                   # (steps, 2)
                    ref = ref_cache[key] = (r[:, 0].tolist(), r[:, 1].tolist())    # per step r0, r1
            self._ref.append(ref)
        # The per-step form of every mass, split by kind so step() needs no
        # per-mass dispatch: (index, M00, M01, M10, M11, N0, N1, ...).
        self._ops = [(i, *self._maps[i][:6], *self._ref[i], len(self._ref[i][0]))
                     for i, kind in enumerate(self._kind) if kind == "operator" and self._ref[i] is not None]
        self._ops_live = [i for i, kind in enumerate(self._kind) if kind == "operator" and self._ref[i] is None]
        self._free = [(i, *self._maps[i][:6]) for i, kind in enumerate(self._kind) if kind == "free"]
        self._walls = [(i, *self._maps[i][:6], self._params[i][2].x_w)
                       for i, kind in enumerate(self._kind) if kind == "wall"]

    def _ref_term(self, i: int, k: int) -> tuple[float, float]:
        ref = self._ref[i]
        if ref is not None and k < len(ref[0]):
            return ref[0][k], ref[1][k]
        ext = self._params[i][2]
        gk = self._maps[i][6]
        t0 = k * self.dt_s
        r0 = r1 = 0.0
        for s in range(self.substeps):
            xh = ext.reference(t0 + s * self.h_s)
            r0 += gk[s, 0] * xh
            r1 += gk[s, 1] * xh
        return r0, r1

    def step(self, u) -> None:
        """Advance every mass by one control period with forces ``u`` (N), shape (n,)."""
        k = self.k
        xs, vs = self.x, self.v
        for i, m00, m01, m10, m11, n0, n1, ref0, ref1, n_ref in self._ops:
            x, v, ui = xs[i], vs[i], u[i]
            if k < n_ref:
                r0 = ref0[k]
                r1 = ref1[k]
            else:
                r0, r1 = self._ref_term(i, k)
            xs[i] = m00 * x + m01 * v + n0 * ui + r0
            vs[i] = m10 * x + m11 * v + n1 * ui + r1
        for i in self._ops_live:
            m00, m01, m10, m11, n0, n1 = self._maps[i][:6]
            x, v, ui = xs[i], vs[i], u[i]
            r0, r1 = self._ref_term(i, k)
            xs[i] = m00 * x + m01 * v + n0 * ui + r0
            vs[i] = m10 * x + m11 * v + n1 * ui + r1
        for i, m00, m01, m10, m11, n0, n1 in self._free:
            x, v, ui = xs[i], vs[i], u[i]
            xs[i] = m00 * x + m01 * v + n0 * ui
            vs[i] = m10 * x + m11 * v + n1 * ui
        for i, m00, m01, m10, m11, n0, n1, xw in self._walls:
            x, v, ui = xs[i], vs[i], u[i]
            xn = m00 * x + m01 * v + n0 * ui
            vn = m10 * x + m11 * v + n1 * ui
            if x > xw or xn > xw or (v > 0.0 and vn < 0.0):
                self._loop(i, ui, k)
            else:
                xs[i], vs[i] = xn, vn
        self.k = k + 1

    def _loop(self, i: int, u: float, k: int) -> None:
        """Sub-step by sub-step, exactly as :meth:`PointMassDevice._advance`."""
        self.substep_loops += 1
        m, c, wall = self._params[i]
        xw, kw, bw = wall.x_w, wall.k, wall.b
        h = self.h_s
        x, v = self.x[i], self.v[i]
        for _ in range(self.substeps):
            pen = x - xw
            f = 0.0
            if pen > 0.0:
                f = kw * pen + bw * v
                if f < 0.0:
                    f = 0.0
            a = (u - f - c * v) / m
            v = v + h * a
            x = x + h * v
        self.x[i], self.v[i] = x, v

    def contact_force(self, i: int) -> float:
        """Contact force ``f_e`` of mass ``i`` now (N, >= 0 pressing; 0 unless a wall)."""
        if self._kind[i] != "wall":
            return 0.0
        return self._params[i][2].normal_force(self.x[i], self.v[i])


def _reference_values(reference, t_s: np.ndarray) -> np.ndarray:
    """``reference(t)`` over an array of times: vectorised for the model's own
    reference types (same formulas as their ``__call__``), a loop otherwise."""
    from hapbridge.sim_devices.models import Ramp, Sine, Step, Trace

    if isinstance(reference, Sine):
        return reference.amplitude_m * np.sin(reference.omega_rad_per_s * t_s)
    if isinstance(reference, Ramp):
        return reference.slope_m_per_s * t_s
    if isinstance(reference, Step):
        return np.where(t_s >= reference.at_s, reference.value_m, 0.0)
    if isinstance(reference, Trace):
        return np.interp(t_s, reference.t, reference.x)
    flat = np.array([reference(float(t)) for t in np.asarray(t_s).ravel()], dtype=float)
    return flat.reshape(np.shape(t_s))
