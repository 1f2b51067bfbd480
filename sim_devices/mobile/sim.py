"""Constrained multi-robot simulator: N nonholonomic mobile manipulators,
optionally holding one object rigidly at their end-effectors.

This is the slave-site physics of thesis chapters 5-7, kept separate from the
controllers' model (:mod:`hapbridge.models.mobile` supplies the geometry and
the closed-form end-effector kinematics (A.3), nothing of the dynamics). All robots and the object live in ONE Pinocchio model so each step
costs a handful of C++ calls:

- robot i: ``q_i = [x, y, theta_b, theta_1, theta_2]``, reduced velocity
  ``eta_i = [v, omega, theta_1_dot, theta_2_dot]``, ``q_i_dot = H(q_i) eta_i``
  (4.24), so the nonholonomic constraint (4.13) holds by construction;
- the object: a body with position ``[x, y, z]`` and yaw ``psi`` (roll and
  pitch are held level: a 2-link arm cannot impose orientation, and the thesis'
  object model ``M_o = diag(m_o, m_o, m_o, I_o)`` has the same four
  coordinates), velocity ``nu_o`` = their rates;
- grasp i: the end-effector point of robot i coincides with a point ``r_i``
  fixed in the object, three holonomic constraints
  ``phi_i = p_EE_i(q) - (p_o + R_z(psi) r_i) = 0`` (position-only grasp).

With ``nu = [eta_1 .. eta_N, nu_o]`` the equations of motion are the KKT system

    [ M_bar  Jc^T   ] [ nu_dot ]   [ tau_bar + w_o - h_bar ]
    [ Jc     -eps I ] [  -lam  ] = [ b_c                   ]

with ``M_bar = H^T M H``, ``h_bar = H^T (C(q, q_dot) q_dot + G + M H_dot nu)``
(4.26), ``w_o`` the environment and external wrench on the object's rows,
``Jc = d phi/dq H``, ``lam_i`` the force the object exerts on end-effector i
and ``eps = 1e-10`` a regularisation for arm singularities. Integration is semi-implicit Euler on ``nu`` with the base
pose advanced along the exact arc for the step's ``(v, omega)``.

Drift correction. With ``gamma = Jc_dot nu`` (the constraint's curvature
term) this update gives ``phi_next = phi + dt Jc nu_next + dt^2/2 gamma + O(dt^3)``.
The constraint row ``b_c = -gamma/2 - Jc nu/dt - beta phi/dt^2`` makes
``phi_next = (1 - beta) phi + O(dt^3)``: a discrete Baumgarte with gains
``1/dt``, ``beta/dt^2`` whose curvature term is weighted for the step actually
taken. Classical Baumgarte (``b_c = -gamma - 2 w Jc nu - w^2 phi``) is kept as
an option; with it the O(dt^2) curvature error per step leaves a steady drift
``~ dt gamma / w`` (2.8 mm at w = 50 rad/s for a passively falling held
object, against 3.3 um here; docs/mobile_model.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import eigenpy
import numpy as np
import pinocchio as pin

from hapbridge.errors import ConfigError, DeviceCommandError, DeviceFaultError
from hapbridge.models.mobile import (
    NETA,
    NQ,
    MobileManipulatorParams,
    RobotIndices,
    add_mobile_manipulator,
    ee_kinematics,
)
from hapbridge.sim_devices.mobile.environment import FreeSpace
from hapbridge.validate import check_array, check_integer, check_number

__all__ = ["RobotSetup", "ObjectSetup", "RobotSensors", "TeamSensors", "StepOutput", "MobileSim"]

LWA = pin.LOCAL_WORLD_ALIGNED
_ns = time.perf_counter_ns
_total = np.add.reduce
"""Sum of every entry (``_total(a, axis=None)`` = ``a.sum()`` without its Python wrapper)."""
GRASP_TOLERANCE_M = 1e-3
"""Largest initial grasp mismatch accepted when grasp points are given explicitly."""


class _cached:
    """A computed-on-first-read attribute (like ``functools.cached_property``,
    without its per-read lock, which costs several us on the 1 kHz path)."""

    def __init__(self, func) -> None:
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = self.func(obj)
        obj.__dict__[self.name] = value   # later reads find the instance attribute first
        return value


@dataclass(frozen=True)
class RobotSetup:
    """One robot of the team.

    Parameters
    ----------
    params : MobileManipulatorParams
        True (simulated) geometry and inertias.
    q0 : array_like, shape (5,)
        Initial ``[x, y, theta_b, theta_1, theta_2]`` (m, rad).
    eta0 : array_like, shape (4,)
        Initial ``[v, omega, theta_1_dot, theta_2_dot]``; with an object the
        team's velocity is projected onto the grasp constraints.
    """

    params: MobileManipulatorParams
    q0: Sequence[float]
    eta0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ObjectSetup:
    """The carried object (a body with position and yaw, held level).

    Parameters
    ----------
    mass_kg : float
        ``m_o`` (> 0).
    inertia_kgm2 : float
        ``I_o`` about the vertical through its centre (> 0).
    pose0 : array_like, shape (4,)
        Initial ``[x, y, z, psi]`` (m, rad).
    grasp_points_m : array_like, shape (N, 3), optional
        Grasp points in the object frame; ``None`` takes each end-effector's
        initial position. Given points must match the initial end-effectors
        within 1 mm.
    """

    mass_kg: float
    inertia_kgm2: float
    pose0: Sequence[float]
    grasp_points_m: Sequence[Sequence[float]] | None = None


@dataclass(frozen=True)
class RobotSensors:
    """What a controller may read from one robot: encoders, odometry-grade base
    pose and a wrist force sensor.

    Attributes
    ----------
    t_s : float
    base_pose : ndarray (3,)        x, y, theta_b (m, rad)
    arm_q : ndarray (2,)            theta_1, theta_2 (rad)
    q : ndarray (5,)
    eta : ndarray (4,)              v, omega, theta_1_dot, theta_2_dot
    wheel_rates_rps : ndarray (2,)  theta_R_dot, theta_L_dot (rad/s)
    ee_force_n : ndarray (3,)       force the object exerts on the end-effector (world frame, N)
    """

    t_s: float
    base_pose: np.ndarray
    arm_q: np.ndarray
    q: np.ndarray
    eta: np.ndarray
    wheel_rates_rps: np.ndarray
    ee_force_n: np.ndarray


@dataclass(frozen=True)
class TeamSensors:
    """The :class:`RobotSensors` of all N robots as stacked arrays (read-only), for
    batched controllers: the same readings, nothing more.

    Attributes
    ----------
    t_s : float
    q : ndarray (N, 5)
    eta : ndarray (N, 4)
    ee_force_n : ndarray (N, 3)   force the object exerts on each end-effector (world frame, N)
    wheel_r, wheel_d : ndarray (N,)
        Wheel radius ``R`` and half track ``D`` (m) of each robot, for
        :attr:`wheel_rates_rps` (4.23).
    """

    t_s: float
    q: np.ndarray
    eta: np.ndarray
    ee_force_n: np.ndarray
    wheel_r: np.ndarray
    wheel_d: np.ndarray

    @_cached
    def wheel_rates_rps(self) -> np.ndarray:
        """``[theta_R_dot, theta_L_dot]`` per robot (N, 2), rad/s (4.23)."""
        eta = self.eta
        w = np.empty((eta.shape[0], 2))
        w[:, 0] = (eta[:, 0] + self.wheel_d * eta[:, 1]) / self.wheel_r
        w[:, 1] = (eta[:, 0] - self.wheel_d * eta[:, 1]) / self.wheel_r
        w.flags.writeable = False
        return w


@dataclass(frozen=True)
class StepOutput:
    """Everything the simulator knows after a step (ground truth, for logs and checks).

    Forces and accelerations are those that acted during the step; positions
    and velocities are the state at its end. N robots. The grasp matrix, the
    internal force and the drift are computed when first read.

    Attributes
    ----------
    t_s : float
    q : ndarray (N, 5)
    eta, eta_dot : ndarray (N, 4)
    ee_pos_m, ee_vel_mps : ndarray (N, 3)
    ee_force_n : ndarray (N, 3)
        Force the object exerts on each end-effector (what a wrist sensor reads).
    grasp_force_n : ndarray (N, 3)
        Force each end-effector exerts on the object (``-ee_force_n``).
    object_pose, object_twist, object_accel : ndarray (4,)
        ``[x, y, z, psi]`` and its first and second derivatives (zeros without object).
    object_external_wrench : ndarray (4,)
        Environment + external ``[f_x, f_y, f_z, m_z]`` on the object.
    grasp_arm_m : ndarray (N, 3)
        Grasp points relative to the object centre, world frame.
    grasp_residual_m : ndarray (N, 3)
        ``p_EE_i - p_grasp_i``.
    nonholonomic_violation_mps : ndarray (N,)
        Lateral base velocity over the last step (x_dot sin th - y_dot cos th).
    """

    t_s: float
    q: np.ndarray
    eta: np.ndarray
    eta_dot: np.ndarray
    ee_pos_m: np.ndarray
    ee_vel_mps: np.ndarray
    ee_force_n: np.ndarray
    grasp_force_n: np.ndarray
    object_pose: np.ndarray
    object_twist: np.ndarray
    object_accel: np.ndarray
    object_external_wrench: np.ndarray
    grasp_arm_m: np.ndarray
    grasp_residual_m: np.ndarray
    nonholonomic_violation_mps: np.ndarray

    @_cached
    def grasp_drift_m(self) -> np.ndarray:
        """``|p_EE_i - p_grasp_i|`` (N,), m."""
        return np.sqrt(np.sum(self.grasp_residual_m ** 2, axis=1))

    @_cached
    def grasp_drift_max_m(self) -> float:
        """Largest grasp drift (m)."""
        # sqrt is monotonic: the sqrt of the largest square norm is the largest norm, exactly
        return math.sqrt(max([x * x + y * y + z * z for x, y, z in self.grasp_residual_m.tolist()]))

    @_cached
    def grasp_matrix(self) -> np.ndarray:
        """``G`` (4, 3N) with ``h_o = G h``, ``h = grasp_force_n.ravel()``:
        force rows ``I_3``, yaw-moment row ``[-r_y, r_x, 0]`` per grasp."""
        n = self.grasp_arm_m.shape[0]
        g = np.zeros((4, 3 * n))
        for i in range(n):
            g[0, 3 * i] = g[1, 3 * i + 1] = g[2, 3 * i + 2] = 1.0
            g[3, 3 * i] = -self.grasp_arm_m[i, 1]
            g[3, 3 * i + 1] = self.grasp_arm_m[i, 0]
        return g

    @_cached
    def internal_force_n(self) -> np.ndarray:
        """``(I - G^+ G) h`` (3N,): the part of the grasp forces that does not
        move the object (``h = G^+ h_o + (I - G^+ G) h_int``)."""
        hvec = self.grasp_force_n.reshape(-1)
        g = self.grasp_matrix
        if g.shape[1] <= 3:         # one grasp: G (4x3) has full column rank, no internal force
            return np.zeros_like(hvec)
        gh = g @ hvec
        gg = g @ g.T
        # G G^T = [[N I_3, c], [c^T, S]]: its Schur complement on the moment row,
        # S - |c|^2 / N = sum_i |r_i - r_mean|^2 (plane), is > 0 unless every grasp arm is
        # the same; then G^+ = G^T (G G^T)^-1 and a 4 x 4 solve replaces the SVD of pinv
        n = g.shape[1] // 3
        if gg[3, 3] - (gg[0, 3] ** 2 + gg[1, 3] ** 2) / n > 1e-9 * gg[3, 3]:
            return hvec - g.T @ np.linalg.solve(gg, gh)
        return hvec - np.linalg.pinv(g) @ gh


class MobileSim:
    """N mobile manipulators (N >= 1), optionally rigidly grasping one object.

    Parameters
    ----------
    robots : sequence of RobotSetup
    obj : ObjectSetup, optional
    environment : object with ``wrench(pose, twist) -> (4,)``
        Acts on the object (default :class:`FreeSpace`).
    dt_s : float
        Step (control period), default 1 ms.
    substeps : int
        Integration sub-steps per step (inputs held), default 1.
    drift_beta : float
        Grasp drift correction in [0, 1]: each step aims at
        ``phi_next = (1 - beta) phi`` (default 0.3; see the module notes).
    baumgarte_omega_rps : float, optional
        If given, use classical Baumgarte stabilisation instead
        (``phi_dd + 2 w phi_d + w^2 phi = 0``, critically damped), which
        leaves an O(dt/w) steady drift; kept for comparison.
    """

    def __init__(self, robots: Sequence[RobotSetup], obj: ObjectSetup | None = None, environment=None,
                 dt_s: float = 1e-3, substeps: int = 1, drift_beta: float = 0.3,
                 baumgarte_omega_rps: float | None = None) -> None:
        robots = list(robots)
        if not robots:
            raise ConfigError("robots", robots, "needs at least one robot")
        self.dt_s = check_number("dt_s", dt_s, positive=True)
        self.substeps = check_integer("substeps", substeps, minimum=1)
        check_number("drift_beta", drift_beta, nonneg=True, le=1.0)
        if baumgarte_omega_rps is not None:
            check_number("baumgarte_omega_rps", baumgarte_omega_rps, nonneg=True)
        self.environment = FreeSpace() if environment is None else environment
        if not callable(getattr(self.environment, "wrench", None)):
            raise ConfigError("environment", environment, "must have a wrench(pose, twist) method")
        g = robots[0].params.gravity_mps2
        for i, r in enumerate(robots):
            if not isinstance(r.params, MobileManipulatorParams):
                raise ConfigError(f"robots[{i}].params", r.params, "must be a MobileManipulatorParams")
            if r.params.gravity_mps2 != g:
                raise ConfigError(f"robots[{i}].params.gravity_mps2", r.params.gravity_mps2,
                                  f"must equal robots[0]'s {g} (one world)")
        self.n_robots = n = len(robots)
        self.params = [r.params for r in robots]
        self.gravity_mps2 = g
        self.has_object = obj is not None

        model, q0, nu0 = self._team_model(robots, obj)
        self._grasps(model, q0, obj, n)
        self.model = model
        self.data = model.createData()
        # Pinocchio 4.1's crba returns the full symmetric matrix; older versions
        # filled only the upper triangle. Check once instead of symmetrising each step.
        m_check = pin.crba(model, self.data, q0)
        self._symmetrise = not np.array_equal(m_check, m_check.T)

        self._work_arrays(obj, n)
        w = 0.0 if baumgarte_omega_rps is None else float(baumgarte_omega_rps)
        self._kp, self._kd = w * w, 2.0 * w
        self._beta = None if baumgarte_omega_rps is not None else float(drift_beta)

        self.q = q0.copy()
        self.nu = np.concatenate(nu0)
        self.t_s = 0.0
        self._zeros_n3 = np.zeros((n, 3))
        self._zeros_n3.flags.writeable = False
        self._zeros4 = np.zeros(4)
        self._zeros4.flags.writeable = False
        self._last_lam = np.zeros(self.nc)
        self._last_nu_dot = np.zeros(self.nnu)
        self._last_ext = self._zeros4
        self._last_nh = np.zeros(n)
        self.timing_ns = {"model": 0, "solve": 0, "integrate": 0, "outputs": 0}
        self._sensors_for: StepOutput | None = None
        self._sensors: list[RobotSensors] = []
        self._team_sensors: TeamSensors | None = None
        if self.has_object:
            self._project_velocity()
        else:
            self._evaluate()
        self._output = self._make_output()

    def _team_model(self, robots: list, obj):
        """One Pinocchio model for the whole team (and the object's four joints): the model, the
        initial configuration and velocities."""
        model = pin.Model()
        model.name = "mobile_team"
        self._idx: list[RobotIndices] = [add_mobile_manipulator(model, r.params, f"r{i}_") for i, r in enumerate(robots)]
        q0 = np.concatenate([check_array(f"robots[{i}].q0", r.q0, (NQ,)) for i, r in enumerate(robots)])
        nu0 = [check_array(f"robots[{i}].eta0", r.eta0, (NETA,)) for i, r in enumerate(robots)]
        self._iq_obj = model.nq
        if obj is not None:
            m_o = check_number("object.mass_kg", obj.mass_kg, positive=True)
            i_o = check_number("object.inertia_kgm2", obj.inertia_kgm2, positive=True)
            pose0 = check_array("object.pose0", obj.pose0, (4,))
            eye = pin.SE3.Identity()
            jx = model.addJoint(0, pin.JointModelPX(), eye, "obj_x")
            jy = model.addJoint(jx, pin.JointModelPY(), eye, "obj_y")
            jz = model.addJoint(jy, pin.JointModelPZ(), eye, "obj_z")
            jpsi = model.addJoint(jz, pin.JointModelRZ(), eye, "obj_yaw")
            model.appendBodyToJoint(jpsi, pin.Inertia(m_o, np.zeros(3), i_o * np.eye(3)), eye)
            self.object_mass_kg, self.object_inertia_kgm2 = m_o, i_o
            q0 = np.concatenate([q0, pose0])
            nu0.append(np.zeros(4))
            self._jpsi = jpsi
        model.gravity = pin.Motion(np.array([0.0, 0.0, -self.gravity_mps2]), np.zeros(3))
        self._ee_frames = [ix.ee_frame for ix in self._idx]
        return model, q0, nu0

    def _grasps(self, model, q0: np.ndarray, obj, n: int) -> None:
        """The grasp points (given, or from the initial end-effector positions) and their frames."""
        # grasp points from the initial end-effector positions; the frames on
        # the object are for cross-checks and viewers (the step uses closed forms)
        self.grasp_frames: list[int] = []
        if obj is not None:
            pose0 = q0[self._iq_obj:]
            data = model.createData()
            pin.framesForwardKinematics(model, data, q0)
            ee0 = np.array([data.oMf[f].translation for f in self._ee_frames])
            c, s = math.cos(pose0[3]), math.sin(pose0[3])
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            if obj.grasp_points_m is None:
                grasp = (ee0 - pose0[:3]) @ rot  # rows: R^T (p - p_o)
            else:
                grasp = check_array("object.grasp_points_m", obj.grasp_points_m, (n, 3))
                mismatch = np.linalg.norm(pose0[:3] + grasp @ rot.T - ee0, axis=1)
                if np.max(mismatch) > GRASP_TOLERANCE_M:
                    worst = int(np.argmax(mismatch))
                    raise ConfigError(f"object.grasp_points_m[{worst}]", grasp[worst].tolist(),
                                      f"is {mismatch[worst]:.4g} m from robot {worst}'s end-effector at t=0 "
                                      f"(must be within {GRASP_TOLERANCE_M} m)")
            self.grasp_points_m = grasp.copy()
            self.grasp_points_m.flags.writeable = False
            for i in range(n):
                self.grasp_frames.append(model.addFrame(pin.Frame(
                    f"grasp{i}", self._jpsi, pin.SE3(np.eye(3), grasp[i].copy()), pin.FrameType.OP_FRAME)))
        else:
            self.grasp_points_m = np.zeros((0, 3))

    def _work_arrays(self, obj, n: int) -> None:
        """The step's preallocated work arrays: H, the wheel maps, the KKT system and its LU, the
        scatter indices of the closed-form kinematics."""
        model = self.model
        self.nq = model.nq
        self.nnu = NETA * n + (4 if obj is not None else 0)
        self.nc = 3 * n if obj is not None else 0
        self._H = np.zeros((self.nq, self.nnu))
        for i in range(n):
            self._H[NQ * i + 2, NETA * i + 1] = 1.0
            self._H[NQ * i + 3, NETA * i + 2] = 1.0
            self._H[NQ * i + 4, NETA * i + 3] = 1.0
        if obj is not None:
            self._H[self._iq_obj:, NETA * n:] = np.eye(4)
        self._E = np.zeros((n, NETA, NETA))
        self._R = np.array([p.wheel_radius_m for p in self.params])
        self._D = np.array([p.half_track_m for p in self.params])
        for i, p in enumerate(self.params):
            r, d = p.wheel_radius_m, p.half_track_m
            self._E[i] = [[1 / r, 1 / r, 0, 0], [d / r, -d / r, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        self._E_all = np.zeros((NETA * n, NETA * n))
        for i in range(n):
            self._E_all[NETA * i:NETA * i + NETA, NETA * i:NETA * i + NETA] = self._E[i]
        self._kkt = np.zeros((self.nnu + self.nc, self.nnu + self.nc))
        # Eigen's LU through eigenpy (a dependency of pin): reusing one decomposition
        # object costs ~6 us for the 25 x 25 KKT against ~10 us for np.linalg.solve
        self._lu = eigenpy.PartialPivLU(self.nnu + self.nc)
        self._rhs = np.zeros(self.nnu + self.nc)
        # closed-form end-effector kinematics (A.3) of each robot's Pinocchio branch
        # (same geometry: add_mobile_manipulator) from models.mobile.ee_kinematics, on
        # Python floats, written into the work arrays with one fancy-index assignment each
        nr = NETA * n
        self._geom = [(float(p.link1_length_m), float(p.link2_length_m)) for p in self.params]
        self._h_flat = np.array([[(NQ * i) * self.nnu + NETA * i, (NQ * i + 1) * self.nnu + NETA * i]
                                 for i in range(n)]).reshape(-1)        # H entries cos, sin of each base
        self._a0_idx = np.array([[NQ * i, NQ * i + 1] for i in range(n)]).reshape(-1)
        self._a0 = np.zeros(self.nq)                      # H_dot nu (base x, y rows only)
        # places in Jc of ee_kinematics' J_eta entries (9 per robot, all robots), then of
        # the object's yaw column (2 per grasp), so one scatter writes both
        jc_idx = []
        for i in range(n):
            r0, c0 = 3 * i, NETA * i
            jc_idx += [(r0, c0), (r0, c0 + 1), (r0, c0 + 2), (r0, c0 + 3),
                       (r0 + 1, c0), (r0 + 1, c0 + 1), (r0 + 1, c0 + 2), (r0 + 1, c0 + 3), (r0 + 2, c0 + 3)]
        if obj is not None:
            jc_idx += [(r, nr + 3) for r in range(3 * n) if r % 3 < 2]     # rows x, y of each grasp
        self._jc_flat = np.array([r * self.nnu + c for r, c in jc_idx], dtype=np.intp)
        self._jc = np.zeros((max(self.nc, 3 * n), self.nnu))   # Jc = d phi/dq H (robot blocks, object columns)
        if obj is not None:
            for i in range(n):
                self._jc[3 * i:3 * i + 3, nr:nr + 3] = -np.eye(3)
            self._grasp_list = [tuple(float(v) for v in row) for row in self.grasp_points_m]
        self._ev: dict[str, np.ndarray] = {}
        # a tiny compliance eps = 1e-10 (m/s^2)/N in the constraint rows keeps the KKT
        # regular at arm singularities (lam changes by eps * lam, i.e. nothing measurable)
        self._kkt[self.nnu:, self.nnu:] = -1e-10 * np.eye(self.nc)

    # --- model evaluation ----------------------------------------------------

    def _update_H(self, q: np.ndarray) -> np.ndarray:
        h = self._H
        for i in range(self.n_robots):
            th = q[NQ * i + 2]
            h[NQ * i, NETA * i] = math.cos(th)
            h[NQ * i + 1, NETA * i] = math.sin(th)
        return h

    def _evaluate(self) -> None:
        """Model terms at the current ``(q, nu)``, cached in ``self._ev`` for the
        next integration step and for the outputs.

        Pinocchio gives ``M`` (crba) and ``h = C q_dot + G + M H_dot nu`` (rnea).
        The end-effector position, ``J_eta = d p_EE/dq H`` and the classical
        acceleration ``gamma = J_eta_dot nu`` are the closed forms of (A.3),
        :func:`hapbridge.models.mobile.ee_kinematics` (tested equal to
        Pinocchio's frame placement, Jacobian and classical acceleration in
        tests/sim_devices/test_mobile_sim.py); the grasp terms are closed forms too.
        """
        model, data = self.model, self.data
        q, nu = self.q, self.nu
        n, nr = self.n_robots, NETA * self.n_robots
        ql, nl = q.tolist(), nu.tolist()
        ee_pos, jcv, hv, ee_vel, gamma, a0v = ee_kinematics(self._geom, ql, nl)
        h = self._H
        h.flat[self._h_flat] = hv
        a0 = self._a0
        a0[self._a0_idx] = a0v
        qd = h @ nu
        m = pin.crba(model, data, q)
        if self._symmetrise:
            m = np.triu(m) + np.triu(m, 1).T
        bias = pin.rnea(model, data, q, qd, a0)        # C(q, q_dot) q_dot + G + M H_dot nu
        ev = self._ev
        ev["h"], ev["m"], ev["bias"] = h, m, bias
        ev["ee_pos"] = np.array(ee_pos).reshape(n, 3)
        ev["ee_vel"] = np.array(ee_vel).reshape(n, 3)
        if self.has_object:
            # grasp points p_g = p_o + R_z(psi) r_i (a level body with yaw); their columns
            # of d phi/dq are [-I, -(e_z x R r_i)] (the -I block is set once)
            io = self._iq_obj
            xo, yo, zo, pso = ql[io:io + 4]
            vxo, vyo, vzo, psod = nl[nr:nr + 4]
            c, s_ = math.cos(pso), math.sin(pso)
            psid2 = psod * psod
            rw, phi, jcnu, yaw = [], [], [], []
            for i, (gx, gy, gz) in enumerate(self._grasp_list):
                k = 3 * i
                rx, ry = c * gx - s_ * gy, s_ * gx + c * gy
                rw += (rx, ry, gz)
                yaw += (ry, -rx)
                gamma[k] += psid2 * rx                 # minus the grasp point's centripetal acceleration
                gamma[k + 1] += psid2 * ry
                phi += (ee_pos[k] - xo - rx, ee_pos[k + 1] - yo - ry, ee_pos[k + 2] - zo - gz)
                # Jc nu = EE velocity - grasp point velocity
                jcnu += (ee_vel[k] - (vxo - psod * ry), ee_vel[k + 1] - (vyo + psod * rx), ee_vel[k + 2] - vzo)
            self._jc.flat[self._jc_flat] = jcv + yaw
            ev["jc"], ev["rw"] = self._jc, np.array(rw).reshape(n, 3)
            ev["phi_l"], ev["jcnu_l"], ev["phi"] = phi, jcnu, np.array(phi)
        ev["gamma_l"] = gamma

    def _project_velocity(self) -> None:
        """Remove the part of ``nu`` that violates the grasps (M_bar-orthogonal projection)."""
        self._evaluate()
        ev = self._ev
        h, jc = ev["h"], ev["jc"]
        mb = h.T @ ev["m"] @ h
        minv_jt = np.linalg.solve(mb, jc.T)
        self.nu = self.nu - minv_jt @ np.linalg.solve(jc @ minv_jt, jc @ self.nu)
        self._evaluate()

    # --- the step ------------------------------------------------------------

    def _check_tau(self, tau: object) -> np.ndarray:
        if type(tau) is np.ndarray and tau.shape == (self.n_robots, NETA) and tau.dtype == np.float64:
            # a finite sum means every entry is finite (inf or NaN anywhere makes it inf/NaN);
            # only a non-finite sum (possibly an overflow) needs the element-wise check
            if not math.isfinite(_total(tau, axis=None)) and not np.isfinite(tau).all():
                raise DeviceCommandError("tau must be finite (got NaN or inf); state unchanged")
            return tau
        try:
            t = np.asarray(tau, dtype=float)
        except (TypeError, ValueError):
            raise DeviceCommandError(f"tau must be numbers of shape ({self.n_robots}, 4), got {tau!r}") from None
        if t.shape == (NETA,) and self.n_robots == 1:
            t = t.reshape(1, NETA)
        if t.shape != (self.n_robots, NETA):
            raise DeviceCommandError(f"tau must have shape ({self.n_robots}, 4), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise DeviceCommandError("tau must be finite (got NaN or inf); state unchanged")
        return t

    def step(self, tau: object, external_wrench: object = None) -> StepOutput:
        """Advance by ``dt_s`` with torques held.

        Parameters
        ----------
        tau : array_like, shape (N, 4)
            ``[tau_R, tau_L, tau_1, tau_2]`` per robot (N m).
        external_wrench : array_like, shape (4,), optional
            Extra ``[f_x, f_y, f_z, m_z]`` on the object (N, N m), added to
            the environment's.

        Returns
        -------
        StepOutput

        Raises
        ------
        DeviceCommandError
            Wrong shape or non-finite input (nothing is changed).
        """
        t = self._check_tau(tau)
        ext = self._zeros4
        if external_wrench is not None:
            try:
                ext = np.asarray(external_wrench, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise DeviceCommandError(f"external_wrench must be 4 numbers, got {external_wrench!r}") from None
            if ext.shape != (4,) or not np.all(np.isfinite(ext)):
                raise DeviceCommandError(f"external_wrench must be 4 finite numbers, got {external_wrench!r}")
        tau_bar_robots = self._E_all @ t.reshape(-1)
        q0 = self.q.tolist()
        h_sub = self.dt_s / self.substeps
        for _ in range(self.substeps):
            self._substep(tau_bar_robots, ext, h_sub)
            tic = _ns()
            self._evaluate()
            self.timing_ns["model"] += _ns() - tic
        self.t_s += self.dt_s
        tic = _ns()
        # lateral base velocity over the step, from the integrated poses
        q, nh = self.q.tolist(), []
        for iq in range(0, NQ * self.n_robots, NQ):
            thm = 0.5 * (q[iq + 2] + q0[iq + 2])
            nh.append(((q[iq] - q0[iq]) * math.sin(thm) - (q[iq + 1] - q0[iq + 1]) * math.cos(thm)) / self.dt_s)
        self._last_nh = np.array(nh)
        self._output = self._make_output()
        self.timing_ns["outputs"] += _ns() - tic
        return self._output

    def _substep(self, tau_bar_robots: np.ndarray, ext: np.ndarray, dt: float) -> None:
        """One semi-implicit Euler step from the cached evaluation ``self._ev``."""
        q, nu, ev = self.q, self.nu, self._ev
        nr, nnu = NETA * self.n_robots, self.nnu
        tic = _ns()
        h = ev["h"]
        rhs = self._rhs
        rhs[:nnu] = -(h.T @ ev["bias"])
        rhs[:nr] += tau_bar_robots
        if self.has_object:
            iobj = self._iq_obj
            wrench = np.asarray(self.environment.wrench(q[iobj:iobj + 4], nu[nr:nr + 4]), dtype=float) + ext
            self._last_ext = wrench
            rhs[nr:nnu] += wrench
            jc = ev["jc"]
            if self._beta is not None:
                # aim the end of the step at phi_next = (1 - beta) phi, curvature included
                kb = self._beta / (dt * dt)
                rhs[nnu:] = [-0.5 * g - jn / dt - kb * ph
                             for g, jn, ph in zip(ev["gamma_l"], ev["jcnu_l"], ev["phi_l"])]
            else:   # classical Baumgarte on the constraint acceleration
                kd, kp = self._kd, self._kp
                rhs[nnu:] = [-g - kd * jn - kp * ph for g, jn, ph in zip(ev["gamma_l"], ev["jcnu_l"], ev["phi_l"])]
            k = self._kkt
            np.matmul(h.T @ ev["m"], h, out=k[:nnu, :nnu])   # M_bar = H^T M H, in place
            k[:nnu, nnu:] = jc.T
            k[nnu:, :nnu] = jc
            self._lu.compute(k)
            sol = self._lu.solve(rhs)
            if not math.isfinite(_total(sol, axis=None)) and not np.isfinite(sol).all():   # (a sum could overflow)
                raise DeviceFaultError("mobile simulator: singular constraint system (grasps incompatible?); "
                                       "state left at t = %.6f s" % self.t_s)
            nu_dot = sol[:nnu]
            self._last_lam = -sol[nnu:]
        else:
            self._lu.compute(h.T @ ev["m"] @ h)
            nu_dot = self._lu.solve(rhs[:nnu])
        tic2 = _ns()
        self.timing_ns["solve"] += tic2 - tic
        # semi-implicit Euler: velocities first, then positions with the new velocities
        nu += dt * nu_dot
        self._last_nu_dot = nu_dot
        ql, nl = q.tolist(), nu.tolist()               # scalar math on floats: cheaper than numpy items
        for i in range(self.n_robots):
            iq, iv = NQ * i, NETA * i
            v, w = nl[iv], nl[iv + 1]
            th = ql[iq + 2]
            half = 0.5 * w * dt
            sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
            chord = v * dt * sinc                  # exact arc for constant (v, omega)
            ql[iq] += chord * math.cos(th + half)
            ql[iq + 1] += chord * math.sin(th + half)
            ql[iq + 2] += w * dt
            ql[iq + 3] += dt * nl[iv + 2]
            ql[iq + 4] += dt * nl[iv + 3]
        q[:] = ql
        if self.has_object:
            q[self._iq_obj:] += dt * nu[nr:]
        self.timing_ns["integrate"] += _ns() - tic2

    # --- views ---------------------------------------------------------------

    def _make_output(self) -> StepOutput:
        n = self.n_robots
        nr = NETA * n
        q, nu, ev = self.q.copy(), self.nu.copy(), self._ev
        nu_dot = self._last_nu_dot
        for a in (q, nu, nu_dot, self._last_lam, ev["ee_pos"], ev["ee_vel"], self._last_nh):
            a.setflags(write=False)      # (cheaper than a.flags.writeable = False)
        if self.has_object:
            io = self._iq_obj
            lam = self._last_lam.reshape(n, 3)
            pose, twist, accel = q[io:], nu[nr:], nu_dot[nr:]
            arm, residual = ev["rw"], ev["phi"].reshape(n, 3)
        else:
            lam = self._zeros_n3
            pose = twist = accel = self._zeros4
            arm = residual = self._zeros_n3
        return StepOutput(
            self.t_s, q[:NQ * n].reshape(n, NQ), nu[:nr].reshape(n, NETA), nu_dot[:nr].reshape(n, NETA),
            ev["ee_pos"], ev["ee_vel"], lam, -lam, pose, twist, accel, self._last_ext, arm, residual,
            self._last_nh)

    def output(self) -> StepOutput:
        """The latest :class:`StepOutput` (the initial state before any step)."""
        return self._output

    def sensors(self) -> list[RobotSensors]:
        """What each robot's controller may see (see :class:`RobotSensors`).

        Built once per step (later calls in the same step return the same
        objects); the arrays are read-only views of the step's output.
        """
        out = self._output
        if self._sensors_for is out:
            return list(self._sensors)
        eta = out.eta
        wheels = np.empty((self.n_robots, 2))
        wheels[:, 0] = (eta[:, 0] + self._D * eta[:, 1]) / self._R
        wheels[:, 1] = (eta[:, 0] - self._D * eta[:, 1]) / self._R
        wheels.flags.writeable = False
        q, f = out.q, out.ee_force_n
        self._sensors = [RobotSensors(out.t_s, q[i, :3], q[i, 3:], q[i], eta[i], wheels[i], f[i])
                         for i in range(self.n_robots)]
        self._sensors_for = out
        return list(self._sensors)

    def team_sensors(self) -> TeamSensors:
        """The readings of :meth:`sensors` for all robots at once, as stacked
        read-only arrays (:class:`TeamSensors`); built once per step."""
        out = self._output
        ts = self._team_sensors
        if ts is None or ts.t_s != out.t_s or ts.q is not out.q:
            ts = self._team_sensors = TeamSensors(out.t_s, out.q, out.eta, out.ee_force_n, self._R, self._D)
        return ts

    def energy(self) -> tuple[float, float]:
        """Kinetic and potential energy of the team + object (J); the potential
        includes the environment's spring when it has ``potential_energy_j``."""
        h = self._update_H(self.q)
        m = pin.crba(self.model, self.data, self.q)
        m = np.triu(m) + np.triu(m, 1).T
        qd = h @ self.nu
        kin = 0.5 * float(qd @ m @ qd)
        pot = float(pin.computePotentialEnergy(self.model, self.data, self.q))
        if self.has_object and hasattr(self.environment, "potential_energy_j"):
            pot += float(self.environment.potential_energy_j(self.q[self._iq_obj:]))
        return kin, pot

