"""A 2-DOF planar master arm double (thesis section 7.3) behind the device interface.

Physics: a two-link arm in a vertical plane (joint 1 at the base, gravity
along ``-y``), its rigid-body dynamics from Pinocchio (an engine independent of
the controller's closed-form regressor in :mod:`hapbridge.control.arc.master`;
only the geometry -- forward kinematics and Jacobian, known to both -- is the
shared :class:`~hapbridge.control.arc.master.PlanarArm`, tested against
Pinocchio's frames)::

    M(q) q_dd + C(q, q_dot) q_dot + G(q) = J(q)^T (u + F_h(t)) - b q_dot + tau_stop(q, q_dot)

with the actuator force ``u`` (Cartesian, N, the command) held over the control
period and converted to joint torques by ``J^T`` at every sub-step (what a
device's servo does), the operator's force ``F_h`` (a force-signal operator
of :mod:`hapbridge.sim_devices.models`; section 7.3's
``[0.5 sin(pi t), sin(pi t)]`` N by default), viscous joint friction ``b`` and
joint end stops (stiff spring-dampers beyond the joint limits, so the arm never
reaches the stretched singularity ``q2 = 0``). Semi-implicit Euler in
``substeps`` per nominal period.

What the device reports (as a real haptic master would): the end-effector
position **relative to its home pose** and its velocity (Cartesian, the
device frame), and the operator force measured by a handle force sensor.
``command_force`` takes the Cartesian actuator force ``u_mc`` of (7.2).

Until :meth:`activate` the arm rests at home (in its cradle: a site opens its
devices and then waits for its peer, and an uncommanded arm must not fall onto
its stops meanwhile); its physics and the operator's time start at activation.

Time comes from a clock, as for :class:`~hapbridge.sim_devices.point_mass.PointMassDevice`:
each ``read()`` / ``command_force()`` first integrates up to the clock's present
(real time in a daemon, a :class:`~hapbridge.sim_devices.clock.FakeClock` in
simulations and tests). ``disconnect()`` simulates an unplugged device.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from hapbridge.control.arc.master import PlanarArm
from hapbridge.drivers.base import Clock, DeviceSpec, HapticDevice, Sample, Status, monotonic_ns
from hapbridge.errors import ConfigError, DeviceDisconnectedError
from hapbridge.sim_devices.clock import catch_up
from hapbridge.sim_devices.models import make_force_operator

__all__ = ["MasterArmDevice", "build_arm_model"]

SECTION_7_3_OPERATOR = {"kind": "sines", "amplitude_n": [0.5, 1.0], "omega_rad_per_s": [math.pi, math.pi]}


def build_arm_model(link_masses_kg: Sequence[float], link_inertias_kgm2: Sequence[float],
                    link_coms_m: Sequence[float], link_lengths_m: Sequence[float],
                    gravity_mps2: float) -> tuple[pin.Model, int]:
    """Pinocchio model of the planar 2-link arm: two revolute-z joints, gravity ``-g e_y``.

    Returns
    -------
    model : pinocchio.Model
        nq = nv = 2; ``q1`` from the ``x`` axis, ``q2`` relative to link 1.
    ee_frame : int
        Frame id of the end-effector (the tip of link 2).
    """
    model = pin.Model()
    model.name = "master_arm"
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "q1")
    model.appendBodyToJoint(j1, pin.Inertia(float(link_masses_kg[0]), np.array([link_coms_m[0], 0.0, 0.0]),
                                            float(link_inertias_kgm2[0]) * np.eye(3)), pin.SE3.Identity())
    j2 = model.addJoint(j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([link_lengths_m[0], 0.0, 0.0])), "q2")
    model.appendBodyToJoint(j2, pin.Inertia(float(link_masses_kg[1]), np.array([link_coms_m[1], 0.0, 0.0]),
                                            float(link_inertias_kgm2[1]) * np.eye(3)), pin.SE3.Identity())
    ee = model.addFrame(pin.Frame("ee", j2, pin.SE3(np.eye(3), np.array([link_lengths_m[1], 0.0, 0.0])),
                                  pin.FrameType.OP_FRAME))
    model.gravity = pin.Motion(np.array([0.0, -float(gravity_mps2), 0.0]), np.zeros(3))
    return model, ee


def _number(key: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"device.{key}", v, "must be a finite number")
    if positive and v <= 0:
        raise ConfigError(f"device.{key}", v, "must be > 0")
    if nonneg and v < 0:
        raise ConfigError(f"device.{key}", v, "must be >= 0")
    return float(v)


def _pair(key: str, v: Any, **rule: bool) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(f"device.{key}", v, "must be a list of 2 numbers (link 1, link 2)")
    try:
        return _number(key, v[0], **rule), _number(key, v[1], **rule)
    except ConfigError as exc:
        raise ConfigError(exc.key, list(v), f"both entries {exc.rule}") from None


class MasterArmDevice(HapticDevice):
    """The 2-DOF planar master arm of section 7.3 (see the module notes).

    Parameters
    ----------
    link_masses_kg, link_inertias_kgm2 : (float, float)
        ``m1, m2`` (1 kg each) and ``I1, I2`` about the centres of mass (0.2 kg m^2).
    link_coms_m, link_lengths_m : (float, float)
        ``lc1, lc2`` (0.05 m) and ``L1, L2`` (0.1 m).
    gravity_mps2 : float
    home_q_rad : (float, float)
        Joint angles of the home pose (the origin of the reported position) and
        of the initial state; default ``(0, pi/2)``: end-effector at (0.1, 0.1) m.
    joint_min_rad, joint_max_rad : (float, float)
        Joint limits; beyond them an end stop pushes back.
    stop_stiffness_nm_per_rad, stop_damping_nms_per_rad : float
        End-stop spring and damper.
    joint_friction_nms_per_rad : float
        Viscous friction ``b`` in both joints.
    max_force_n : float
        Actuator force limit (norm of the Cartesian command).
    nominal_rate_hz : float
    substeps : int
        Integration sub-steps per nominal period.
    operator : table, optional
        Force-signal operator (``kind = "sines" | "trace" | "none"``,
        :func:`~hapbridge.sim_devices.models.make_force_operator`); default the
        section-7.3 input.
    clock : Clock, optional
    """

    type_name = "master-arm"

    def __init__(self, link_masses_kg: Sequence[float] = (1.0, 1.0), link_inertias_kgm2: Sequence[float] = (0.2, 0.2),
                 link_coms_m: Sequence[float] = (0.05, 0.05), link_lengths_m: Sequence[float] = (0.1, 0.1),
                 gravity_mps2: float = 9.8, home_q_rad: Sequence[float] = (0.0, math.pi / 2),
                 joint_min_rad: Sequence[float] = (-2.5, 0.1), joint_max_rad: Sequence[float] = (2.5, 3.0),
                 stop_stiffness_nm_per_rad: float = 20.0, stop_damping_nms_per_rad: float = 1.0,
                 joint_friction_nms_per_rad: float = 0.0, max_force_n: float = 40.0,
                 nominal_rate_hz: float = 1000.0, substeps: int = 1, operator: Mapping[str, Any] | None = None,
                 clock: Clock | None = None, base_dir: Path | None = None) -> None:
        super().__init__()
        masses = _pair("link_masses_kg", link_masses_kg, positive=True)
        inertias = _pair("link_inertias_kgm2", link_inertias_kgm2, nonneg=True)
        coms = _pair("link_coms_m", link_coms_m, nonneg=True)
        lengths = _pair("link_lengths_m", link_lengths_m, positive=True)
        self.q_min = _pair("joint_min_rad", joint_min_rad)
        self.q_max = _pair("joint_max_rad", joint_max_rad)
        if not all(lo < hi for lo, hi in zip(self.q_min, self.q_max)):
            raise ConfigError("device.joint_max_rad", list(joint_max_rad), "must be above joint_min_rad")
        home = _pair("home_q_rad", home_q_rad)
        if not all(lo <= h <= hi for lo, h, hi in zip(self.q_min, home, self.q_max)):
            raise ConfigError("device.home_q_rad", list(home_q_rad), "must lie within the joint limits")
        self.k_stop = _number("stop_stiffness_nm_per_rad", stop_stiffness_nm_per_rad, nonneg=True)
        self.b_stop = _number("stop_damping_nms_per_rad", stop_damping_nms_per_rad, nonneg=True)
        self.friction = _number("joint_friction_nms_per_rad", joint_friction_nms_per_rad, nonneg=True)
        rate = _number("nominal_rate_hz", nominal_rate_hz, positive=True)
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ConfigError("device.substeps", substeps, "must be an integer >= 1")
        g = _number("gravity_mps2", gravity_mps2, nonneg=True)
        self.spec = DeviceSpec(model="master-arm (2-DOF planar, thesis 7.3)", manufacturer="hapbridge (simulated)",
                               sensed_dof=2, actuated_dof=2,
                               max_force_n=_number("max_force_n", max_force_n, positive=True),
                               max_stiffness_n_per_m=2e4, max_damping_ns_per_m=2e3,
                               workspace_radius_m=lengths[0] + lengths[1], nominal_rate_hz=rate,
                               has_force_sensor=True)
        self.operator_table = dict(SECTION_7_3_OPERATOR if operator is None else operator)
        """The operator's table as configured (the section-7.3 input by default): a site stores it
        with its records, and the audit projects its periodic input out before reading lags."""
        self.operator = make_force_operator(self.operator_table, 2, base_dir=base_dir, key="device.operator")
        self.model, self._ee = build_arm_model(masses, inertias, coms, lengths, g)
        self.data = self.model.createData()
        self.geometry = PlanarArm(lengths[0], lengths[1], coms[0], coms[1], g)
        self.h_s = 1.0 / (rate * substeps)
        self.clock: Clock = clock or monotonic_ns
        self.home_q = np.array(home)
        self.home_x, self._j = self._kinematics(self.home_q)
        self._x = list(self.home_x)
        self._f_h_t, self._f_h = math.nan, [0.0, 0.0]
        self.q = self.home_q.copy()
        self.qd = np.zeros(2)
        self._u = [0.0, 0.0]
        self._t_ns = self._t0_ns = 0
        self._connected = True
        self.catch_up_skips = 0
        self.stop_hits = 0

    @classmethod
    def from_config(cls, options: Mapping[str, Any], *, clock: Clock | None = None,
                    base_dir: Path | None = None) -> "MasterArmDevice":
        """Build from a config table (``operator`` is a sub-table; a trace file is
        resolved against ``base_dir``)."""
        opts = dict(options)
        if base_dir is not None:
            opts["base_dir"] = base_dir
        elif "base_dir" in opts:
            raise ConfigError("device.base_dir", opts["base_dir"], "unknown option for master-arm")
        return super().from_config(opts, clock=clock)

    # --- fault injection -----------------------------------------------------------

    def disconnect(self) -> None:
        """Simulate an unplugged device: every later call raises."""
        self._connected = False

    def _check(self) -> None:
        if not self._connected:
            raise DeviceDisconnectedError("master-arm double disconnected")

    # --- physics ---------------------------------------------------------------------

    def _kinematics(self, q) -> tuple[list[float], list[list[float]]]:
        """End-effector position (2 floats) and Jacobian (2 x 2 nested floats) of the arm's geometry
        (closed forms, tested equal to Pinocchio's frame placement and Jacobian)."""
        j11, j12, j21, j22 = self.geometry.jacobian(q)
        return list(self.geometry.forward(q)), [[j11, j12], [j21, j22]]

    def _operator_force(self, t_s: float) -> list[float]:
        """``F_h(t)`` (2 floats), evaluated once per instant (the read and the next sub-step share it)."""
        if t_s != self._f_h_t:
            self._f_h_t, self._f_h = t_s, self.operator.value(t_s)
        return self._f_h

    def _stops(self, q: list[float], qd: list[float]) -> list[float]:
        tau = [0.0, 0.0]
        for i in range(2):
            if q[i] > self.q_max[i]:
                tau[i] = -self.k_stop * (q[i] - self.q_max[i]) - self.b_stop * max(qd[i], 0.0)
            elif q[i] < self.q_min[i]:
                tau[i] = -self.k_stop * (q[i] - self.q_min[i]) - self.b_stop * min(qd[i], 0.0)
        return tau

    def _advance(self) -> None:
        now = self.clock()
        n, h = catch_up(now, self._t_ns, self.h_s)
        if n <= 0:
            if n < 0:                                       # a stalled process: jump, holding the state
                self.catch_up_skips += 1
                self._t_ns = now
            return
        t = (self._t_ns - self._t0_ns) * 1e-9
        model, data, b = self.model, self.data, self.friction
        q, qd, (j0, j1) = self.q.tolist(), self.qd.tolist(), self._j
        u0, u1 = self._u
        (q1_lo, q2_lo), (q1_hi, q2_hi) = self.q_min, self.q_max
        for _ in range(n):
            f0, f1 = self._operator_force(t)
            a0, a1 = u0 + f0, u1 + f1
            tau = [j0[0] * a0 + j1[0] * a1 - b * qd[0], j0[1] * a0 + j1[1] * a1 - b * qd[1]]   # J^T (u + F_h) - b q_dot
            if not (q1_lo <= q[0] <= q1_hi and q2_lo <= q[1] <= q2_hi):
                st = self._stops(q, qd)
                tau = [tau[0] + st[0], tau[1] + st[1]]
                self.stop_hits += 1
            acc = pin.aba(model, data, np.array(q), np.array(qd), np.array(tau)).tolist()
            qd = [qd[0] + h * acc[0], qd[1] + h * acc[1]]
            q = [q[0] + h * qd[0], q[1] + h * qd[1]]
            t += h
            self._x, (j0, j1) = self._kinematics(q)
        self.q = np.array(q)
        self.qd = np.array(qd)
        self._j = [j0, j1]
        self._t_ns = now

    def time_s(self) -> float:
        """Plant time since open (s)."""
        return (self._t_ns - self._t0_ns) * 1e-9

    # --- hooks -------------------------------------------------------------------------

    def _open(self) -> None:
        self._connected = True
        self._t0_ns = self._t_ns = self.clock()
        self.q = self.home_q.copy()
        self.qd = np.zeros(2)
        self._u = [0.0, 0.0]
        self._x, self._j = self._kinematics(self.q)
        self._f_h_t = math.nan

    def _activate(self) -> None:
        # Until it is activated the arm rests at home in its cradle (a site opens its devices,
        # then waits for its peer: an uncommanded arm would otherwise fall onto its end stops
        # meanwhile); the operator's time starts when the device goes live, as the point mass's.
        self._t0_ns = self._t_ns = self.clock()
        self.q = self.home_q.copy()
        self.qd = np.zeros(2)
        self._x, self._j = self._kinematics(self.q)
        self._f_h_t = math.nan

    def _close(self) -> None:
        self._u = [0.0, 0.0]

    def _read(self) -> Sample:
        self._check()
        self._advance()
        (j00, j01), (j10, j11) = self._j
        qd0, qd1 = self.qd.tolist()
        (x0, x1), (h0, h1) = self._x, self.home_x
        return Sample(timestamp_ns=self._t_ns, seq=self._next_seq(), position_m=np.array((x0 - h0, x1 - h1)),
                      velocity_m_s=np.array((j00 * qd0 + j01 * qd1, j10 * qd0 + j11 * qd1)),
                      force_n=np.array(self._operator_force(self.time_s())), status=Status.SIMULATED)

    def _apply_force(self, force_n: np.ndarray) -> None:
        if self._connected:
            self._advance()
            self._u = force_n.tolist()
        else:
            self._u = [0.0, 0.0]
            raise DeviceDisconnectedError("master-arm double disconnected")
