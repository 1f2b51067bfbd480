"""Mobile bases of the slaves in the null space, with delayed velocity consensus (7.2.3; 6.3.2 reused).

Section 7.2.3 controls the platforms "in the null space" of the
end-effector task as in sections 6.3.1-6.3.2, with a platform reference
derived from ``x_m(t - T)`` through the object filter and velocity consensus
over the slaves' graph. Per robot ``i`` (reduced velocity ``eta_i``, 4)::

    v_p,i   = X_p,d_dot + k_bp (X_p,d - X_p,i)
              + g_c sum_j (w_ij / d_i) [X_p,j_dot(t - T_d) - X_p,i_dot]       (after (6.43); (6.44))
    tau_N,i = -k_pv N_i^T M_i N_i (eta_i - J_p,i^+ v_p,i)                         (6.39)-(6.44)

with ``N_i = I - J_o,i J_i`` the dynamically consistent null-space projector of
the end-effector Jacobian (6.31) on the controller's inertia estimate. Every
piece is the chapter-6 code: :func:`~hapbridge.control.cooperative.platform_tracking_velocity`,
the batched null space, platform inverse and null-space inertia term of
:mod:`hapbridge.control.cooperative`, and the delayed graph terms of
:mod:`hapbridge.control.graph`.

What the null space can do here (docs/arc.md): for this 4-DOF nonholonomic
robot the null space of the 3-D end-effector task is one-dimensional,
``[v, omega, theta_1_dot, theta_2_dot] ∝ [0, 1, -1, 0]`` (spin in place while
the arm counter-turns), which does not move the platform's position; the
platform reference therefore shapes only the heading, and the platform
positions follow the object through the arm kinematics, with bounded errors.

Pure math: numpy arrays in and out; explicit ``dt``; no clocks, no I/O.
"""

from __future__ import annotations

import numpy as np

from hapbridge.control.cooperative import (
    batched_null_space,
    batched_null_space_inertia,
    inertia_along,
    is_null_direction,
    null_space_inertia_along,
    platform_inverse_rows,
    platform_tracking_velocity,
)
from hapbridge.control.graph import DelayedConsensus, DelayedSignals, Graph

__all__ = ["NullSpaceBases", "NULL_DIRECTION"]

NULL_DIRECTION = (0.0, 1.0, -1.0, 0.0)
"""Null direction of the end-effector task of the chapter-4 robot (``cos theta_1 != 0``)."""


class NullSpaceBases:
    """Null-space platform control with delayed velocity consensus for ``N`` robots.

    Parameters
    ----------
    graph : Graph
        The slaves' communication graph (delays ``T_d``).
    dt_s : float
        Control period (s).
    k_pv_per_s : float
        Null-space velocity gain ``k_pv`` (1/s).
    k_bp_per_s : float
        Platform position gain ``k_bp`` (1/s).
    consensus_gain : float
        ``g_c``, weight of the delayed velocity consensus in ``v_p``.

    Attributes
    ----------
    vp_ref : ndarray, shape (N, 2)
        The last platform reference velocities (m/s).
    """

    def __init__(self, graph: Graph, dt_s: float, k_pv_per_s: float, k_bp_per_s: float,
                 consensus_gain: float) -> None:
        self.graph = graph
        self.k_pv = float(k_pv_per_s)
        self.k_bp = float(k_bp_per_s)
        self.g_c = float(consensus_gain)
        self.bus = DelayedSignals(graph.n_agents, 2, dt_s, graph.max_delay_s())
        self.consensus = DelayedConsensus(graph)
        self.vp_ref = np.zeros((graph.n_agents, 2))
        self.m_hat = self.m_hat_inv = None
        self._m_d = None
        self._rank1 = False

    def set_inertia(self, m_hat: np.ndarray, m_hat_inv: np.ndarray, j: np.ndarray) -> None:
        """A new inertia estimate (N, 4, 4), its inverse and the Jacobians (N, 3, 4) it was taken at.

        Call it whenever the estimate is re-evaluated (every ``m_hat_period_s``).
        It also checks there that ``J d = 0`` for ``d = [0, 1, -1, 0]`` (which the
        closed form of the null-space term needs; it holds identically for the
        chapter-4 robot, whose ``omega`` and ``theta_1_dot`` columns are equal).
        """
        self.m_hat, self.m_hat_inv = m_hat, m_hat_inv
        self._m_d = inertia_along(m_hat, NULL_DIRECTION)
        self._rank1 = is_null_direction(j, NULL_DIRECTION)

    def torque(self, *, eta: np.ndarray, j: np.ndarray, jp: np.ndarray, xp_m: np.ndarray, xp_d_m: np.ndarray,
               xp_d_mps: np.ndarray) -> np.ndarray:
        """The null-space torques ``tau_N`` (N, 4) of this period (after :meth:`set_inertia`).

        Parameters
        ----------
        eta : ndarray, shape (N, 4)
        j : ndarray, shape (N, 3, 4)
            End-effector Jacobians (``p_EE_dot = J eta``).
        jp : ndarray, shape (N, 2, 4)
            Platform Jacobians (``X_p_dot = J_p eta``).
        xp_m : ndarray, shape (N, 2)
            Platform positions (m).
        xp_d_m : ndarray, shape (N, 2)
            Desired platform positions.
        xp_d_mps : ndarray, shape (2,) or (N, 2)
            Desired platform velocity.
        """
        xp_dot = np.matmul(jp, eta[:, :, None])[:, :, 0]
        self.bus.push(xp_dot)
        vp = platform_tracking_velocity(xp_d_mps, xp_d_m, xp_m, self.k_bp)
        if self.g_c:
            vp = vp + self.g_c * self.consensus(xp_dot, self.bus)       # (6.44), each agent hears its neighbours
        self.vp_ref = vp
        zeta = platform_inverse_rows(jp.tolist(), vp.tolist())          # J_p^+ v_p
        if self._rank1:                                 # the closed form of N^T M N s (rank-1 null space)
            s = [[e - z for e, z in zip(er, zr)] for er, zr in zip(eta.tolist(), zeta)]
            k = -self.k_pv
            return np.array([[k * x for x in row] for row in null_space_inertia_along(self._m_d, s)])
        s = eta - np.array(zeta)
        _, n_proj = batched_null_space(j, self.m_hat_inv)   # e.g. at theta_1 = +-90 deg
        return -self.k_pv * batched_null_space_inertia(n_proj, self.m_hat, s)
