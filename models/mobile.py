"""Nonholonomic mobile manipulator: a differential-drive base carrying a 2-link arm.

The model of thesis chapter 4 and appendix A, built with Pinocchio from the
geometry and inertias of tables 5.1 / 6.1 instead of the appendix' hand-written
(and partly misprinted) matrices. Everything here is deterministic math: no
I/O, no clocks. Conventions (see ``docs/mobile_model.md``):

- ``q = [x, y, theta_b, theta_1, theta_2]`` (m, m, rad, rad, rad): axle
  midpoint, heading, arm yaw relative to the heading, and the **elevation** of
  link 2 above the horizontal (the (A.3) convention), so
  ``p_EE = [x + l2 c2 cos(theta_b + theta_1), y + l2 c2 sin(theta_b + theta_1), l1 + l2 s2]``.
- ``eta = [v, omega, theta_1_dot, theta_2_dot]`` (4.6)/(4.20), ``q_dot = H(q) eta``
  (4.24).
- ``tau = [tau_R, tau_L, tau_1, tau_2]`` (N m); wheel rates
  ``theta_R_dot = (v + D omega) / R``, ``theta_L_dot = (v - D omega) / R`` (4.23),
  so ``D`` is half the wheel separation.

Pinocchio's kinematic tree is x-prismatic, y-prismatic, z-revolute (base), then
z-revolute (joint 1) and a revolute about the platform's -y axis after the yaw
(joint 2, so that a positive angle raises the end-effector). The
differential-drive constraint is not a joint: it enters through ``H``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import pinocchio as pin

from hapbridge.errors import ConfigError
from hapbridge.validate import check_integer, check_number

__all__ = [
    "MobileManipulatorParams",
    "RobotIndices",
    "ReducedDynamics",
    "ModelTerms",
    "MobileManipulatorModel",
    "TeamModel",
    "add_mobile_manipulator",
    "build_model",
    "ee_kinematics",
    "nonholonomic_basis",
    "nonholonomic_basis_dot",
]

NQ = 5
"""Generalized coordinates per robot: x, y, theta_b, theta_1, theta_2."""
NETA = 4
"""Reduced velocities per robot: v, omega, theta_1_dot, theta_2_dot."""
N_BODY_PARAMS = 10
"""Inertial parameters per body in Pinocchio's order (m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz)."""


@dataclass(frozen=True)
class MobileManipulatorParams:
    """Geometry and inertias of one mobile manipulator (tables 5.1 / 6.1).

    Parameters
    ----------
    platform_mass_kg, link1_mass_kg, link2_mass_kg : float
        Masses (> 0). Wheels are massless, as in the thesis.
    platform_inertia_kgm2 : float
        Platform inertia about the vertical through the axle midpoint (>= 0).
    link1_inertia_kgm2, link2_inertia_kgm2 : float
        Link inertias about their centres of mass, isotropic (the appendix'
        (A.4) gives link 2 the same ``I_2`` for yaw and pitch) (>= 0).
    wheel_radius_m : float
        Wheel radius ``R`` (> 0).
    half_track_m : float
        ``D`` of (4.23): half the distance between the wheels (> 0). The thesis
        does not give it; 0.5 m (a 1 m track) is our choice.
    link1_length_m : float
        ``l1``: height of joint 2 above the platform plane (> 0).
    link2_length_m : float
        ``l2``: joint 2 to the end-effector (> 0).
    link1_com_m, link2_com_m : float or None
        Distance from the joint to the link's centre of mass (``L_1``, ``L_2``
        of (A.2)/(A.3)); ``None`` means half the link length.
    gravity_mps2 : float
        Gravitational acceleration (>= 0), table value 9.8.
    """

    platform_mass_kg: float = 32.0
    link1_mass_kg: float = 3.0
    link2_mass_kg: float = 3.0
    platform_inertia_kgm2: float = 1.0
    link1_inertia_kgm2: float = 1.0
    link2_inertia_kgm2: float = 1.0
    wheel_radius_m: float = 0.5
    half_track_m: float = 0.5
    link1_length_m: float = 1.0
    link2_length_m: float = 1.0
    link1_com_m: float | None = None
    link2_com_m: float | None = None
    gravity_mps2: float = 9.8

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in ("link1_com_m", "link2_com_m"):
                continue
            strict = f.name.endswith("mass_kg") or f.name in (
                "wheel_radius_m", "half_track_m", "link1_length_m", "link2_length_m")
            check_number(f.name, value, positive=strict, nonneg=not strict)
        for com, length in (("link1_com_m", "link1_length_m"), ("link2_com_m", "link2_length_m")):
            value = getattr(self, com)
            if value is not None and value > getattr(self, length):
                raise ConfigError(com, value, f"must be <= {length} = {getattr(self, length)}")

    @property
    def lc1_m(self) -> float:
        """Joint 1 to link-1 centre of mass (m)."""
        return self.link1_length_m / 2 if self.link1_com_m is None else float(self.link1_com_m)

    @property
    def lc2_m(self) -> float:
        """Joint 2 to link-2 centre of mass, ``L_2`` of (A.3) (m)."""
        return self.link2_length_m / 2 if self.link2_com_m is None else float(self.link2_com_m)

    def with_inertia_scale(self, scale: float) -> "MobileManipulatorParams":
        """The same geometry with every mass and inertia multiplied by ``scale`` (> 0):
        the robot a controller with a wrong model believes in."""
        from dataclasses import replace

        return replace(self, platform_mass_kg=self.platform_mass_kg * scale, link1_mass_kg=self.link1_mass_kg * scale,
                       link2_mass_kg=self.link2_mass_kg * scale,
                       platform_inertia_kgm2=self.platform_inertia_kgm2 * scale,
                       link1_inertia_kgm2=self.link1_inertia_kgm2 * scale,
                       link2_inertia_kgm2=self.link2_inertia_kgm2 * scale)

    @classmethod
    def table_5_1(cls, **overrides: float) -> "MobileManipulatorParams":
        """Table 5.1 (links 1 m), with optional overrides."""
        return cls(**overrides)

    @classmethod
    def table_6_1(cls, **overrides: float) -> "MobileManipulatorParams":
        """Table 6.1 (links 1.5 m), with optional overrides."""
        return cls(**{"link1_length_m": 1.5, "link2_length_m": 1.5, **overrides})


@dataclass(frozen=True)
class RobotIndices:
    """Where one robot sits inside a (possibly shared) Pinocchio model.

    Attributes
    ----------
    iq : int
        Index of ``x`` in the configuration (and velocity) vector; the robot
        occupies ``iq : iq + 5`` (nq = nv for these joints).
    joint_ids : tuple of int
        Pinocchio joint ids of x, y, theta_b, theta_1, theta_2.
    ee_frame : int
        Frame id of the end-effector point.
    platform_frame : int
        Frame id of the axle midpoint.
    """

    iq: int
    joint_ids: tuple[int, ...]
    ee_frame: int
    platform_frame: int


@dataclass(frozen=True)
class ModelTerms:
    """Everything a controller step usually needs at one state, from one pass.

    Attributes
    ----------
    H : ndarray (5, 4)
    M_bar : ndarray (4, 4)
    bias : ndarray (4,)
        ``C_bar eta + G_bar``.
    G_bar : ndarray (4,)
    ee_pos : ndarray (3,)
    task_jacobian : ndarray (5, 4)
        (4.7): rows x_dot, y_dot, x_EE_dot, y_EE_dot, z_EE_dot.
    task_jdot_eta : ndarray (5,)
    """

    H: np.ndarray
    M_bar: np.ndarray
    bias: np.ndarray
    G_bar: np.ndarray
    ee_pos: np.ndarray
    task_jacobian: np.ndarray
    task_jdot_eta: np.ndarray


@dataclass(frozen=True)
class ReducedDynamics:
    """Terms of the reduced dynamics (4.25)/(4.26): ``M_bar eta_dot + C_bar eta + G_bar = E_bar tau``.

    Attributes
    ----------
    M_bar : ndarray, shape (4, 4)
    C_bar : ndarray, shape (4, 4)
    G_bar : ndarray, shape (4,)
    E_bar : ndarray, shape (4, 4)
    """

    M_bar: np.ndarray
    C_bar: np.ndarray
    G_bar: np.ndarray
    E_bar: np.ndarray


def _isotropic(mass_kg: float, com: np.ndarray, inertia_kgm2: float) -> pin.Inertia:
    return pin.Inertia(float(mass_kg), np.asarray(com, dtype=float), inertia_kgm2 * np.eye(3))


def add_mobile_manipulator(model: pin.Model, params: MobileManipulatorParams, prefix: str = "") -> RobotIndices:
    """Append one mobile manipulator to ``model`` as a new branch from the universe.

    Parameters
    ----------
    model : pinocchio.Model
        Model to extend in place (its ``gravity`` is not touched).
    params : MobileManipulatorParams
    prefix : str
        Prepended to joint and frame names (``"r0_"`` ...).

    Returns
    -------
    RobotIndices
    """
    iq = model.nq
    eye = pin.SE3.Identity()
    jx = model.addJoint(0, pin.JointModelPX(), eye, prefix + "base_x")
    jy = model.addJoint(jx, pin.JointModelPY(), eye, prefix + "base_y")
    jb = model.addJoint(jy, pin.JointModelRZ(), eye, prefix + "base_yaw")
    model.appendBodyToJoint(jb, _isotropic(params.platform_mass_kg, np.zeros(3), params.platform_inertia_kgm2), eye)
    j1 = model.addJoint(jb, pin.JointModelRZ(), eye, prefix + "arm_yaw")
    model.appendBodyToJoint(j1, _isotropic(params.link1_mass_kg, [0.0, 0.0, params.lc1_m], params.link1_inertia_kgm2), eye)
    j2 = model.addJoint(j1, pin.JointModelRevoluteUnaligned(np.array([0.0, -1.0, 0.0])),
                        pin.SE3(np.eye(3), np.array([0.0, 0.0, params.link1_length_m])), prefix + "arm_pitch")
    model.appendBodyToJoint(j2, _isotropic(params.link2_mass_kg, [params.lc2_m, 0.0, 0.0], params.link2_inertia_kgm2), eye)
    fee = model.addFrame(pin.Frame(prefix + "ee", j2, pin.SE3(np.eye(3), np.array([params.link2_length_m, 0.0, 0.0])),
                                   pin.FrameType.OP_FRAME))
    fpl = model.addFrame(pin.Frame(prefix + "platform", jb, eye, pin.FrameType.OP_FRAME))
    return RobotIndices(iq=iq, joint_ids=(jx, jy, jb, j1, j2), ee_frame=fee, platform_frame=fpl)


def build_model(params: MobileManipulatorParams) -> tuple[pin.Model, RobotIndices]:
    """Pinocchio model of one robot, gravity ``-g e_z``.

    Returns
    -------
    model : pinocchio.Model
        nq = nv = 5.
    indices : RobotIndices
    """
    model = pin.Model()
    model.name = "mobile_manipulator"
    idx = add_mobile_manipulator(model, params)
    model.gravity = pin.Motion(np.array([0.0, 0.0, -params.gravity_mps2]), np.zeros(3))
    return model, idx


def nonholonomic_basis(theta_b: float, out: np.ndarray | None = None) -> np.ndarray:
    """``H(q)`` of (4.22)/(4.24): null-space basis of ``A(q) = [sin th, -cos th, 0, 0, 0]``.

    Parameters
    ----------
    theta_b : float
        Heading (rad).
    out : ndarray, shape (5, 4), optional
        Written in place (only the base entries; the rest must hold the identity block).

    Returns
    -------
    ndarray, shape (5, 4)
    """
    if out is None:
        out = np.zeros((NQ, NETA))
        out[2, 1] = out[3, 2] = out[4, 3] = 1.0
    out[0, 0] = math.cos(theta_b)
    out[1, 0] = math.sin(theta_b)
    return out


def nonholonomic_basis_dot(theta_b: float, omega: float) -> np.ndarray:
    """``H_dot = dH/dtheta_b * omega``, shape (5, 4)."""
    out = np.zeros((NQ, NETA))
    out[0, 0] = -math.sin(theta_b) * omega
    out[1, 0] = math.cos(theta_b) * omega
    return out


def ee_kinematics(geometry: list[tuple[float, float]], q: list[float], eta: list[float] | None = None) -> tuple:
    """End-effector kinematics (A.3) of several robots in closed form, on Python floats.

    The one copy of these formulas: the simulator's step and the controllers'
    :meth:`TeamModel.kinematics` both call it (tests compare it with
    Pinocchio's frame placement, Jacobian and classical acceleration). For robot
    ``i`` with links ``(l1, l2)``, ``q_i = [x, y, theta_b, theta_1, theta_2]``,
    ``psi = theta_b + theta_1``, ``c2, s2 = cos, sin theta_2``::

        p_EE  = [x + l2 c2 cos psi,  y + l2 c2 sin psi,  l1 + l2 s2]
        J_eta = d p_EE/dq H = [[cos theta_b, -l2 c2 sin psi, -l2 c2 sin psi, -l2 s2 cos psi],
                               [sin theta_b,  l2 c2 cos psi,  l2 c2 cos psi, -l2 s2 sin psi],
                               [0,            0,              0,              l2 c2         ]]

    (columns ``v, omega, theta_1_dot, theta_2_dot``), and with ``eta_i = [v,
    omega, theta_1_dot, theta_2_dot]`` the velocity ``J_eta eta`` and the
    classical acceleration for ``eta_dot = 0``, ``J_eta_dot eta``.

    Lists of floats in and out: for a few robots scalar math beats dozens of
    tiny numpy calls, and the callers scatter the results into their own work
    arrays.

    Parameters
    ----------
    geometry : list of (l1, l2)
        Link lengths (m) of each robot, ``link1_length_m`` and ``link2_length_m``.
    q : list of float
        ``[q_0, q_1, ...]`` flattened, at least ``5 N`` entries (more are ignored).
    eta : list of float, optional
        ``[eta_0, eta_1, ...]`` flattened, at least ``4 N`` entries.

    Returns
    -------
    ee_pos : list, 3 N
        ``p_EE`` of each robot (m).
    j_eta : list, 9 N
        The non-zero entries of each ``J_eta``, row by row:
        ``J00, J01, J02, J03, J10, J11, J12, J13, J23``.
    base_cs : list, 2 N
        ``cos theta_b, sin theta_b`` of each robot, the entries of ``H`` (4.22).
    ee_vel, ee_acc : list, 3 N each
        ``J_eta eta`` (m/s) and ``J_eta_dot eta`` (m/s^2); empty without ``eta``.
    base_acc : list, 2 N
        ``H_dot eta`` on the base rows, ``[-sin theta_b, cos theta_b] v omega``
        (m/s^2); empty without ``eta``.
    """
    cos, sin = math.cos, math.sin
    ee_pos, j_eta, base_cs, ee_vel, ee_acc, base_acc = [], [], [], [], [], []
    for i, (l1, l2) in enumerate(geometry):
        iq = NQ * i
        x, y, th, th1, th2 = q[iq:iq + NQ]
        cb, sb = cos(th), sin(th)
        psi = th + th1
        cp, sp = cos(psi), sin(psi)
        l2c2, l2s2 = l2 * cos(th2), l2 * sin(th2)
        j01, j11, j03, j13 = -l2c2 * sp, l2c2 * cp, -l2s2 * cp, -l2s2 * sp
        ee_pos += (x + l2c2 * cp, y + l2c2 * sp, l1 + l2s2)
        j_eta += (cb, j01, j01, j03, sb, j11, j11, j13, l2c2)
        base_cs += (cb, sb)
        if eta is not None:
            iv = NETA * i
            v, w, th1d, th2d = eta[iv:iv + NETA]
            vw = v * w
            psid = w + th1d
            ee_vel += (cb * v + j01 * psid + j03 * th2d, sb * v + j11 * psid + j13 * th2d, l2c2 * th2d)
            sq, cross = th2d * th2d + psid * psid, 2.0 * th2d * psid
            ee_acc += (-sb * vw - l2c2 * cp * sq + l2s2 * sp * cross,
                       cb * vw - l2c2 * sp * sq - l2s2 * cp * cross, -l2s2 * th2d * th2d)
            base_acc += (-sb * vw, cb * vw)
    return ee_pos, j_eta, base_cs, ee_vel, ee_acc, base_acc


def _vec(x: object, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(x)}")
    return a


_LOWER_5 = np.tril_indices(NQ, -1)


class MobileManipulatorModel:
    """Kinematics and dynamics of one mobile manipulator (chapter 4).

    Holds Pinocchio data, so one instance must not be shared between threads.

    Parameters
    ----------
    params : MobileManipulatorParams
    """

    nq = NQ
    n_eta = NETA

    def __init__(self, params: MobileManipulatorParams) -> None:
        self.params = params
        self.pin_model, self.indices = build_model(params)
        self.pin_data = self.pin_model.createData()
        self._ee = self.indices.ee_frame
        r, d = params.wheel_radius_m, params.half_track_m
        self._E_bar = np.array([[1 / r, 1 / r, 0, 0], [d / r, -d / r, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        self._T = np.array([[r / 2, r / 2, 0, 0], [r / (2 * d), -r / (2 * d), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        # Bodies that carry mass: platform (joint 3), link 1 (4), link 2 (5); the
        # prismatic joints' bodies are empty and dropped from the regressor.
        self._param_cols = slice(2 * N_BODY_PARAMS, 5 * N_BODY_PARAMS)
        self.n_params = 3 * N_BODY_PARAMS
        # Pinocchio 4's crba fills the whole symmetric matrix (lower triangle copied from the
        # upper); older versions filled the upper triangle only. Check once, mirror only then.
        m = pin.crba(self.pin_model, self.pin_data, np.array([0.1, -0.2, 0.3, 0.4, -0.5]))
        self._mirror = not np.array_equal(m, m.T)

    # --- constraint and input maps ----------------------------------------

    def H(self, q: np.ndarray) -> np.ndarray:
        """Null-space basis ``H(q)`` (5, 4), ``q_dot = H eta`` (4.24)."""
        return nonholonomic_basis(float(_vec(q, NQ, "q")[2]))

    def H_dot(self, q: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``dH/dt`` along ``q_dot = H eta``, shape (5, 4)."""
        return nonholonomic_basis_dot(float(_vec(q, NQ, "q")[2]), float(_vec(eta, NETA, "eta")[1]))

    def A(self, q: np.ndarray) -> np.ndarray:
        """Constraint matrix (4.15) on the full ``q``: ``A q_dot = 0``, shape (1, 5)."""
        th = float(_vec(q, NQ, "q")[2])
        return np.array([[math.sin(th), -math.cos(th), 0.0, 0.0, 0.0]])

    def input_matrix(self, q: np.ndarray) -> np.ndarray:
        """``B(q)`` of (4.10), shape (5, 4): generalized forces ``= B tau``."""
        th = float(_vec(q, NQ, "q")[2])
        r, d = self.params.wheel_radius_m, self.params.half_track_m
        b = np.zeros((NQ, NETA))
        b[0, :2] = math.cos(th) / r
        b[1, :2] = math.sin(th) / r
        b[2, 0], b[2, 1] = d / r, -d / r
        b[3, 2] = b[4, 3] = 1.0
        return b

    def E_bar(self) -> np.ndarray:
        """``H^T B`` (4, 4), constant: ``tau_bar = E_bar tau`` (4.26)."""
        return self._E_bar.copy()

    def wheel_to_eta(self) -> np.ndarray:
        """``T`` with ``eta = T [theta_R_dot, theta_L_dot, theta_1_dot, theta_2_dot]`` (4.23), (4, 4)."""
        return self._T.copy()

    # --- full-coordinate dynamics (4.10) ----------------------------------

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``M(q)`` (5, 5), symmetric positive definite."""
        m = np.array(pin.crba(self.pin_model, self.pin_data, _vec(q, NQ, "q")))
        if self._mirror:
            m[_LOWER_5] = m.T[_LOWER_5]  # this crba filled the upper triangle only; mirror it (exact copy)
        return m

    def coriolis_matrix(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """Pinocchio's Coriolis matrix ``C(q, q_dot)`` (5, 5); ``M_dot - 2C`` is skew."""
        return pin.computeCoriolisMatrix(self.pin_model, self.pin_data, _vec(q, NQ, "q"), _vec(q_dot, NQ, "q_dot")).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``G(q)`` (5,), N or N m."""
        return pin.computeGeneralizedGravity(self.pin_model, self.pin_data, _vec(q, NQ, "q")).copy()

    # --- reduced dynamics (4.25)/(4.26) -----------------------------------

    def reduced(self, q: np.ndarray, eta: np.ndarray) -> ReducedDynamics:
        """``M_bar = H^T M H``, ``C_bar = H^T (M H_dot + C H)``, ``G_bar = H^T G`` (4.26)."""
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        h = self.H(q)
        m = self.mass_matrix(q)
        c = self.coriolis_matrix(q, h @ eta)
        return ReducedDynamics(M_bar=h.T @ m @ h, C_bar=h.T @ (m @ self.H_dot(q, eta) + c @ h),
                               G_bar=h.T @ self.gravity(q), E_bar=self._E_bar.copy())

    def reduced_bias(self, q: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``C_bar eta + G_bar`` (4,) without forming ``C``: ``H^T (nle(q, H eta) + M H_dot eta)``."""
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        h = self.H(q)
        nle = pin.nonLinearEffects(self.pin_model, self.pin_data, q, h @ eta)
        m = self.mass_matrix(q)
        return h.T @ (nle + m @ (self.H_dot(q, eta) @ eta))

    def forward_dynamics(self, q: np.ndarray, eta: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``eta_dot = M_bar^{-1} (E_bar tau - C_bar eta - G_bar)`` for a free robot, (4,)."""
        q = _vec(q, NQ, "q")
        h = self.H(q)
        m_bar = h.T @ self.mass_matrix(q) @ h
        return np.linalg.solve(m_bar, self._E_bar @ _vec(tau, NETA, "tau") - self.reduced_bias(q, eta))

    def terms(self, q: np.ndarray, eta: np.ndarray) -> ModelTerms:
        """:class:`ModelTerms` at ``(q, eta)`` with one pass of Pinocchio calls
        (cheaper than calling the single-purpose methods one by one)."""
        model, data = self.pin_model, self.pin_data
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        h = self.H(q)
        hd_eta = self.H_dot(q, eta) @ eta
        qd = h @ eta
        m = pin.crba(model, data, q)
        m = 0.5 * (m + m.T)
        bias = h.T @ pin.rnea(model, data, q, qd, hd_eta)
        g_bar = h.T @ pin.computeGeneralizedGravity(model, data, q)
        pin.computeJointJacobians(model, data, q)
        pin.forwardKinematics(model, data, q, qd, hd_eta)
        pin.updateFramePlacements(model, data)
        jt = np.empty((5, NETA))
        jt[:2] = h[:2]
        jt[2:] = pin.getFrameJacobian(model, data, self._ee, pin.LOCAL_WORLD_ALIGNED)[:3] @ h
        jd = np.empty(5)
        jd[:2] = hd_eta[:2]
        jd[2:] = pin.getFrameClassicalAcceleration(model, data, self._ee, pin.LOCAL_WORLD_ALIGNED).linear
        return ModelTerms(H=h, M_bar=h.T @ m @ h, bias=bias, G_bar=g_bar,
                          ee_pos=data.oMf[self._ee].translation.copy(), task_jacobian=jt, task_jdot_eta=jd)

    # --- kinematics --------------------------------------------------------

    def ee_position(self, q: np.ndarray) -> np.ndarray:
        """End-effector position in the world (3,), m."""
        pin.framesForwardKinematics(self.pin_model, self.pin_data, _vec(q, NQ, "q"))
        return self.pin_data.oMf[self._ee].translation.copy()

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``d p_EE / d q`` (3, 5), world-aligned."""
        j = pin.computeFrameJacobian(self.pin_model, self.pin_data, _vec(q, NQ, "q"), self._ee, pin.LOCAL_WORLD_ALIGNED)
        return j[:3].copy()

    def ee_jacobian_eta(self, q: np.ndarray) -> np.ndarray:
        """``J_eta = J_q H`` (3, 4): ``p_EE_dot = J_eta eta``."""
        return self.ee_jacobian(q) @ self.H(q)

    def ee_jdot_eta(self, q: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``J_eta_dot eta = J_q H_dot eta + J_q_dot q_dot`` (3,), m/s^2.

        The classical acceleration of the end-effector for ``eta_dot = 0``, so
        ``p_EE_ddot = J_eta eta_dot + ee_jdot_eta``.
        """
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        pin.forwardKinematics(self.pin_model, self.pin_data, q, self.H(q) @ eta, self.H_dot(q, eta) @ eta)
        return pin.getFrameClassicalAcceleration(self.pin_model, self.pin_data, self._ee, pin.LOCAL_WORLD_ALIGNED).linear.copy()

    def platform_jacobian_eta(self, q: np.ndarray) -> np.ndarray:
        """``[x_dot, y_dot] = Jp eta`` (2, 4)."""
        return self.H(q)[:2].copy()

    def task_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``J`` of (4.7)/(A.1) (5, 4): ``[x_dot, y_dot, x_EE_dot, y_EE_dot, z_EE_dot] = J eta``."""
        return np.vstack([self.platform_jacobian_eta(q), self.ee_jacobian_eta(q)])

    def task_jdot_eta(self, q: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``J_dot eta`` of the task Jacobian (5,): base rows ``[-sin th, cos th] v omega``."""
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        hd = self.H_dot(q, eta) @ eta
        return np.concatenate([hd[:2], self.ee_jdot_eta(q, eta)])

    # --- linear parameterisation (4.30) -----------------------------------

    def parameters(self) -> np.ndarray:
        """True parameter vector ``p`` (30,): Pinocchio's 10 dynamic parameters of
        the platform, link 1 and link 2 (about each joint frame)."""
        return np.concatenate([self.pin_model.inertias[j].toDynamicParameters() for j in self.indices.joint_ids[2:]])

    def regressor(self, q: np.ndarray, eta: np.ndarray, eta_dot: np.ndarray) -> np.ndarray:
        """Reduced regressor ``Y_bar`` (4, 30) of (4.30).

        ``Y_bar p = M_bar eta_dot + C_bar eta + G_bar``; built as ``H^T Y`` with
        Pinocchio's joint-torque regressor ``Y(q, q_dot, q_ddot)`` at
        ``q_dot = H eta``, ``q_ddot = H eta_dot + H_dot eta`` (4.24).
        """
        q = _vec(q, NQ, "q")
        eta = _vec(eta, NETA, "eta")
        h = self.H(q)
        qdd = h @ _vec(eta_dot, NETA, "eta_dot") + self.H_dot(q, eta) @ eta
        y = pin.computeJointTorqueRegressor(self.pin_model, self.pin_data, q, h @ eta, qdd)
        return h.T @ y[:, self._param_cols]


class TeamModel:
    """Controller-side kinematics and regressors of ``N`` robots of one geometry, batched.

    What a team of controllers computes every period from sensor-level state
    only (``q``, ``eta``; nothing of the simulator): the end-effector position
    (A.3), its Jacobian in ``eta`` (``J_q H``, (4.24)), the platform Jacobian
    and the reduced regressor (4.30) of every robot. The kinematics are the
    closed forms of (A.3) (:func:`ee_kinematics`, tested equal to
    :class:`MobileManipulatorModel`'s Pinocchio values); the regressors come from ONE Pinocchio call on a model
    holding the N robots as independent branches (its joint-torque regressor
    is block diagonal: robot ``i``'s rows depend only on robot ``i``'s bodies).
    Batching is a computational device: each robot's numbers are exactly its
    own model's.

    Holds Pinocchio data: not thread-safe.

    Parameters
    ----------
    params : MobileManipulatorParams
        Geometry (link lengths, wheel radius, half track); the inertias only
        matter for :meth:`parameters`, which the regressor does not use.
    n_robots : int
    """

    def __init__(self, params: MobileManipulatorParams, n_robots: int) -> None:
        check_integer("n_robots", n_robots, minimum=1)
        self.params = params
        self.n_robots = n = n_robots
        model = pin.Model()
        model.name = "mobile_team_controller"
        self.indices = [add_mobile_manipulator(model, params, f"r{i}_") for i in range(n)]
        model.gravity = pin.Motion(np.array([0.0, 0.0, -params.gravity_mps2]), np.zeros(3))
        self.pin_model = model
        self.pin_data = model.createData()
        self._geometry = [(float(params.link1_length_m), float(params.link2_length_m))] * n
        # kinematics() returns views of one buffer [p_EE (3N) | J (12N) | J_p (8N)]; these are
        # the places of ee_kinematics' outputs in it (all of p_EE, J's 9 non-zero entries per
        # robot, and the cos, sin entries of J_p), so one scatter fills it
        j_nonzero = np.arange(n)[:, None] * 3 * NETA + np.array([0, 1, 2, 3, 4, 5, 6, 7, 11])
        jp_nonzero = np.arange(n)[:, None] * 2 * NETA + np.array([0, NETA])
        self._kin_scatter = np.concatenate([np.arange(3 * n), 3 * n + j_nonzero.reshape(-1),
                                            15 * n + jp_nonzero.reshape(-1)])
        self._kin_zeros = np.zeros(23 * n)
        self.n_params = 3 * N_BODY_PARAMS
        self._agents = np.arange(n)
        # flat indices into the team regressor (5N, 5N*10) of robot i's block
        # rows 5i..5i+4 x columns 50i+20..50i+49, shape (N, 5, 30)
        width = n * NQ * N_BODY_PARAMS
        rows = np.arange(n * NQ).reshape(n, NQ)[:, :, None]
        cols = (np.arange(n) * NQ * N_BODY_PARAMS + 2 * N_BODY_PARAMS)[:, None, None] + np.arange(3 * N_BODY_PARAMS)
        self._yb_idx = rows * width + cols
        # H^T of every robot (N, 4, 5); only the cos/sin entries change
        self._ht = np.zeros((n, NETA, NQ))
        self._ht[:, 1, 2] = self._ht[:, 2, 3] = self._ht[:, 3, 4] = 1.0
        self._ht_flat = np.array([[NETA * NQ * i, NETA * NQ * i + 1] for i in range(n)]).reshape(-1)

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """End-effector positions and Jacobians of every robot (closed forms of (A.3),
        :func:`ee_kinematics`); ``J_p = H[:2]``.

        Parameters
        ----------
        q : ndarray, shape (N, 5)

        Returns
        -------
        ee_pos : ndarray (N, 3), m
        j : ndarray (N, 3, 4)
            ``p_EE_dot = J eta``.
        jp : ndarray (N, 2, 4)
            ``[x_dot, y_dot] = J_p eta``.

        The three are views of one new buffer per call.
        """
        ee, j_eta, base_cs, _, _, _ = ee_kinematics(self._geometry, q.ravel().tolist())
        n = self.n_robots
        buf = self._kin_zeros.copy()
        buf[self._kin_scatter] = ee + j_eta + base_cs
        return buf[:3 * n].reshape(n, 3), buf[3 * n:15 * n].reshape(n, 3, NETA), buf[15 * n:].reshape(n, 2, NETA)

    def regressor(self, q: np.ndarray, eta: np.ndarray, eta_dot: np.ndarray) -> np.ndarray:
        """Reduced regressors ``Y_bar_i`` (N, 4, 30) of (4.30), one Pinocchio call.

        ``Y_bar_i p_i = M_bar_i eta_dot_i + C_bar_i(q_i, eta_i) eta_i + G_bar_i``,
        equal to :meth:`MobileManipulatorModel.regressor` of each robot:
        ``H_i^T Y_i(q_i, H_i eta_i, H_i eta_dot_i + H_dot_i eta_i)``.

        Parameters
        ----------
        q : ndarray (N, 5)
        eta, eta_dot : ndarray (N, 4)

        Returns
        -------
        ndarray (N, 4, 30)
        """
        cos, sin = math.cos, math.sin
        qd, qdd, cs = [], [], []
        for (_, _, th, _, _), (v, w, d1, d2), (vd, wd, dd1, dd2) in zip(q.tolist(), eta.tolist(), eta_dot.tolist()):
            cb, sb = cos(th), sin(th)
            vw = v * w          # H_dot eta: base rows [-sin th, cos th] v omega
            qd += (cb * v, sb * v, w, d1, d2)
            qdd += (cb * vd - sb * vw, sb * vd + cb * vw, wd, dd1, dd2)
            cs += (cb, sb)
        y = pin.computeJointTorqueRegressor(self.pin_model, self.pin_data, q.reshape(-1), np.array(qd),
                                            np.array(qdd))
        # robot i's 5 joint rows x its 3 massive bodies' 30 columns (joints 3-5 of its branch)
        yb = y.take(self._yb_idx)                                                   # (N, 5, 30)
        ht = self._ht
        ht.flat[self._ht_flat] = cs
        return np.matmul(ht, yb)
