"""The slave site of the chapter-7 scheme as one stateful step: N mobile manipulators
rigidly holding one object that touches the environment.

Each period, from what the slave site can sense (every robot's ``q``, ``eta``;
the environment force ``F_e``, assumption 5) and the newest received master
position ``x_m(t - T)``::

    x_od                    = H_r[k_m x_m(t - T)]                                 (7.51)
    x_o, x_o_dot            from the end-effectors through the grasp (7.5), (7.6)
    theta_e_hat             <- EnvironmentEstimator(x_o, x_o_dot, F_e)            (7.33)-(7.37)
    u_S                     = ObjectARC(x_o, x_od, F_e)                            (7.51)-(7.55)
    w                       = u_S on the task axes, PD hold on the other axis and the yaw
    [f_1 .. f_N]            = A_s^+ w + F_int                                      (7.60), (7.61)
    tau_bar_i               = J_i^T f_i + tau_N,i                                  (6.36) force form; null space 6.3.2
    tau_i                   = E_bar^-1 tau_bar_i                                   (4.26)

The stages are separate methods (:meth:`sense`, :meth:`estimate`,
:meth:`object_wrench`, :meth:`bases`, :meth:`torques`) so that a caller can
time them; :meth:`step` runs them in order. The ARC slave site
(:mod:`hapbridge.bridge.runtime.arc`) steps this class once per period; nothing
here keeps a run history.

Pure math (Pinocchio only for the controller's inertia estimate): no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hapbridge.control.arc.bases import NullSpaceBases
from hapbridge.control.arc.distribution import internal_force, slave_weights, squeeze_forces, weighted_pseudo_inverse
from hapbridge.control.arc.estimator import EnvironmentEstimator
from hapbridge.control.arc.slave import ObjectARC, ObjectFromGrasps, ObjectReference
from hapbridge.control.cooperative import grasp_matrix
from hapbridge.control.graph import Graph
from hapbridge.errors import ConfigError
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams, TeamModel

__all__ = ["HoldGains", "SlaveTeamARC", "AXES"]

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class HoldGains:
    """PD hold of the object's coordinates outside the 2-D task space (docs/arc.md).

    Attributes
    ----------
    stiffness_n_per_m, damping_ns_per_m : float
        On the remaining horizontal axis.
    yaw_stiffness_nm_per_rad, yaw_damping_nms_per_rad : float
        On the object's yaw.
    """

    stiffness_n_per_m: float = 2000.0
    damping_ns_per_m: float = 400.0
    yaw_stiffness_nm_per_rad: float = 400.0
    yaw_damping_nms_per_rad: float = 80.0


class SlaveTeamARC:
    """The slave-site laws of chapter 7 for ``N`` robots and one object (see the module notes).

    Parameters
    ----------
    params : MobileManipulatorParams
        The robots' geometry (known; the inertias are not used except through ``m_hat_params``).
    m_hat_params : sequence of MobileManipulatorParams, length N
        The (wrong) models whose inertia weights the dynamically consistent null space.
    grasp_points_m : array_like, shape (N, 3)
        Grasp points in the object frame (design data).
    rest_pose : array_like, shape (4,)
        Object pose ``[x, y, z, psi]`` at the environment's rest point (the task origin).
    task_axes : sequence of str, length 2
        World axes of the 2-D task space; must include ``"z"`` (the weight acts there).
    platform_home_m : array_like, shape (N, 2)
        Platform positions when ``x_od = 0``.
    reference : ObjectReference
    estimator : EnvironmentEstimator
    object_arc : ObjectARC
    hold : HoldGains
    distribution_weights : sequence of float, length N
        One weight per slave: ``Q = diag(q_i) (x) I_3`` of (7.60).
    squeeze_n : float
        Desired internal force per grasp (``f_d``, 0 in section 7.3).
    graph : Graph
    k_pv_per_s, k_bp_per_s, consensus_gain : float
        Base gains (:class:`~hapbridge.control.arc.bases.NullSpaceBases`).
    dt_s : float
    m_hat_period_s : float
        How often the inertia estimate is re-evaluated (it changes slowly).
    """

    def __init__(self, *, params: MobileManipulatorParams, m_hat_params: Sequence[MobileManipulatorParams],
                 grasp_points_m, rest_pose, task_axes: Sequence[str], platform_home_m,
                 reference: ObjectReference, estimator: EnvironmentEstimator, object_arc: ObjectARC,
                 hold: HoldGains, distribution_weights: Sequence[float], squeeze_n: float, graph: Graph,
                 k_pv_per_s: float, k_bp_per_s: float, consensus_gain: float, dt_s: float,
                 m_hat_period_s: float = 0.01) -> None:
        axes = list(task_axes)
        if len(axes) != 2 or len(set(axes)) != 2 or any(a not in AXES for a in axes) or "z" not in axes:
            raise ConfigError("object.task_axes", axes, 'must be two distinct of "x", "y", "z", including "z"')
        self.n = n = len(m_hat_params)
        self.task = [AXES[a] for a in axes]
        self.held = 1 - self.task[0] if self.task[1] == 2 else 1 - self.task[1]   # the horizontal axis not in the task
        self.grasp = np.asarray(grasp_points_m, dtype=float)
        self.grasp_kinematics = ObjectFromGrasps(self.grasp)
        self.rest = [float(v) for v in rest_pose]
        self.platform_home = np.asarray(platform_home_m, dtype=float)
        # task displacement -> horizontal platform displacement (the vertical axis moves no base)
        self.task_to_xy = np.zeros((2, 2))
        for a, w in enumerate(self.task):
            if w < 2:
                self.task_to_xy[w, a] = 1.0
        self.reference, self.estimator, self.object_arc, self.hold = reference, estimator, object_arc, hold
        self.dt_s = float(dt_s)
        self.team_model = TeamModel(params, n)
        self.m_hat_models = [MobileManipulatorModel(p) for p in m_hat_params]
        self.m_hat_every = max(1, int(round(m_hat_period_s / dt_s)))
        self.m_hat = np.zeros((n, 4, 4))
        self.m_hat_inv = np.zeros((n, 4, 4))
        # work arrays of the estimate: every robot's H (only the base cos, sin entries change) and M
        self._h_all = np.zeros((n, 5, 4))
        self._h_all[:, 2, 1] = self._h_all[:, 3, 2] = self._h_all[:, 4, 3] = 1.0
        self._m_all = np.zeros((n, 5, 5))
        # A_s at the held yaw (the hold keeps the yaw there; docs/arc.md) and its weighted inverse (7.60)
        self.a_s = grasp_matrix(self.grasp, self.rest[3])
        self.a_pinv = weighted_pseudo_inverse(self.a_s, slave_weights(distribution_weights))
        c, sn = math.cos(self.rest[3]), math.sin(self.rest[3])
        arms = np.column_stack((c * self.grasp[:, 0] - sn * self.grasp[:, 1], sn * self.grasp[:, 0] + c * self.grasp[:, 1],
                                self.grasp[:, 2]))
        h = squeeze_forces(arms, squeeze_n)
        self.f_int = internal_force(self.a_s, self.a_pinv, h)                  # A_s F_int = 0
        self.bases_law = NullSpaceBases(graph, dt_s, k_pv_per_s, k_bp_per_s, consensus_gain)
        r, d = params.wheel_radius_m, params.half_track_m
        e_bar = np.array([[1 / r, 1 / r, 0, 0], [d / r, -d / r, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        self.e_inv_t = np.ascontiguousarray(np.linalg.inv(e_bar).T)
        self.k = 0
        self._txy = None
        # the last period's signals (for logs and the site's monitor)
        self.x_o = [0.0, 0.0]
        self.xdot_o = [0.0, 0.0]
        self.x_od = [0.0, 0.0]
        self.xdot_od = [0.0, 0.0]
        self.xddot_od = [0.0, 0.0]
        self.pose = list(self.rest)
        self.twist = [0.0] * 4
        self.u_s = [0.0, 0.0]
        self.wrench = [0.0] * 4
        self.ee_forces = np.zeros((n, 3))
        self.xp_d = self.platform_home.copy()
        self.tau_null = np.zeros((n, 4))

    @property
    def theta_e(self) -> list[float]:
        """The environment estimate the slave site sends to the master (6)."""
        return self.estimator.theta

    def sense(self, q: np.ndarray, eta: np.ndarray) -> None:
        """Kinematics of every robot and the object state from the grasp; the inertia estimate when due.

        Parameters
        ----------
        q : ndarray, shape (N, 5)
        eta : ndarray, shape (N, 4)
        """
        self._q, self._eta = q, eta
        ee, j, jp = self.team_model.kinematics(q)
        self._ee, self._j, self._jp = ee, j, jp
        ee_vel = np.matmul(j, eta[:, :, None])[:, :, 0]
        self.pose, self.twist = self.grasp_kinematics(ee.tolist(), ee_vel.tolist())
        a0, a1 = self.task
        self.x_o = [self.pose[a0] - self.rest[a0], self.pose[a1] - self.rest[a1]]
        self.xdot_o = [self.twist[a0], self.twist[a1]]
        if self.k % self.m_hat_every == 0:
            self._update_inertia(q, j)

    def _update_inertia(self, q: np.ndarray, j: np.ndarray) -> None:
        """``M_hat_i = H_i^T M_i(q_i) H_i`` of every robot's (wrong) model, its inverse, and the
        bases law's terms from them; the products are one stacked ``matmul`` each (the same
        products, robot by robot, as ``H.T @ M @ H``)."""
        h, m = self._h_all, self._m_all
        for i, (model, qi) in enumerate(zip(self.m_hat_models, q)):
            th = float(qi[2])
            h[i, 0, 0] = math.cos(th)                 # H(q) of (4.22)/(4.24)
            h[i, 1, 0] = math.sin(th)
            m[i] = model.mass_matrix(qi)
        np.matmul(np.matmul(h.transpose(0, 2, 1), m), h, out=self.m_hat)
        self.m_hat_inv[:] = np.linalg.inv(self.m_hat)
        self.bases_law.set_inertia(self.m_hat, self.m_hat_inv, j)

    def estimate(self, f_e_n: Sequence[float]) -> list[float]:
        """Environment estimator (7.33)-(7.37) on the sensed object state; returns ``theta_e_hat`` (6)."""
        return self.estimator.update(self.x_o, self.xdot_o, f_e_n)

    def object_wrench(self, x_master_m: Sequence[float], f_e_n: Sequence[float]) -> np.ndarray:
        """Reference (7.51), object law (7.53), hold of the other coordinates and the distribution (7.60).

        Returns
        -------
        ndarray, shape (N, 3)
            Force each end-effector is to exert on the object (N).
        """
        self.x_od, self.xdot_od, self.xddot_od = self.reference.step(x_master_m)
        self.u_s = self.object_arc.step(self.x_o, self.xdot_o, self.x_od, self.xdot_od, self.xddot_od, f_e_n,
                                        self.dt_s)
        hg, w = self.hold, [0.0] * 4
        w[self.task[0]], w[self.task[1]] = self.u_s
        hy = self.held
        w[hy] = -hg.stiffness_n_per_m * (self.pose[hy] - self.rest[hy]) - hg.damping_ns_per_m * self.twist[hy]
        w[3] = -hg.yaw_stiffness_nm_per_rad * (self.pose[3] - self.rest[3]) - hg.yaw_damping_nms_per_rad * self.twist[3]
        self.wrench = w
        self.ee_forces = (self.a_pinv @ w + self.f_int).reshape(self.n, 3)     # (7.60)
        return self.ee_forces

    def bases(self) -> np.ndarray:
        """Null-space platform torques (N, 4) with the delayed velocity consensus."""
        (a00, a01), (a10, a11) = self.task_to_xy.tolist() if self._txy is None else self._txy
        self._txy = ((a00, a01), (a10, a11))
        x, v = self.x_od, self.xdot_od
        self.xp_d = self.platform_home + (a00 * x[0] + a01 * x[1], a10 * x[0] + a11 * x[1])
        self.tau_null = self.bases_law.torque(eta=self._eta, j=self._j, jp=self._jp, xp_m=self._q[:, 0:2],
                                              xp_d_m=self.xp_d,
                                              xp_d_mps=np.array((a00 * v[0] + a01 * v[1], a10 * v[0] + a11 * v[1])))
        return self.tau_null

    def torques(self) -> np.ndarray:
        """``tau = E_bar^-1 (J^T f + tau_N)`` per robot, shape (N, 4) (wheel and joint torques, N m)."""
        tau_bar = np.matmul(self._j.transpose(0, 2, 1), self.ee_forces[:, :, None])[:, :, 0] + self.tau_null
        self.k += 1
        return tau_bar @ self.e_inv_t

    def step(self, q: np.ndarray, eta: np.ndarray, f_e_n: Sequence[float], x_master_m: Sequence[float]) -> np.ndarray:
        """One period of the slave site; returns the torques (N, 4).

        Parameters
        ----------
        q, eta : ndarray, shapes (N, 5), (N, 4)
            Sensed robot states.
        f_e_n : sequence of float, shape (2,)
            Measured environment force on the task axes.
        x_master_m : sequence of float, shape (2,)
            Newest received master position ``x_m(t - T)``.
        """
        self.sense(q, eta)
        self.estimate(f_e_n)
        self.object_wrench(x_master_m, f_e_n)
        self.bases()
        return self.torques()

