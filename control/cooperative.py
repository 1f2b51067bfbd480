"""Cooperative control of networked mobile manipulators holding one object (chapter 6).

Per agent ``i`` (reduced velocity ``eta``, shape (n,), n = 4 here):

Operational/null-space decoupling (6.29)-(6.39)
    ``J_o = M^{-1} J^T (J M^{-1} J^T)^{-1}`` (6.31) is the dynamically
    consistent inverse of the end-effector Jacobian ``J`` (m x n, m = 3); its
    null-space projector ``N = I - J_o J``; null-space torques ``N^T tau_0``
    produce no end-effector acceleration (``J M^{-1} N^T = 0``) -- the
    decoupling (6.34)-(6.39). :func:`decoupled_torque` is (6.36).

Load distribution and force reference (6.47)-(6.55)
    ``h_o = G h`` (6.50), ``h^d = G^+ h_o^d`` (6.51) (the Moore-Penrose inverse:
    the distribution with no internal force), ``h_o^d = M_o X_o_dd^d + C_o``
    (6.49 with ``M_o^d = M_o`` and no environment), ``X_ma^d = X_o^d + sigma_i``
    and the force-feedback reference velocity
    ``v_r = X_ma_d_dot - k_a (X_ma - X_ma^d) - k_b (h_i - h_i^d)`` (6.55).

Coordination (6.20)-(6.23), (6.56)-(6.57)
    Sliding vector ``e_x = X_ma_dot - v_r`` (``delta_i`` of 6.56), the delayed
    synchronisation term ``tau_sm = sum_j (w_ij/d_i) [e_xj(t-T_d) - e_xi(t)]``
    (6.23)/(6.57), adaptive compensation ``Y Theta_hat`` with
    ``Theta_hat_dot = -Gamma^{-1} Y^T s`` (6.22).

Null-space platform control (6.40)-(6.44)
    Platform reference velocity ``X_p_d_dot + k_bp (X_p_d - X_p)`` (the
    velocity form of the tracking law after (6.43)) or the delayed velocity
    consensus ``sum_j (w_ij/d_i) X_pj_dot(t - T_d)`` (6.44), resolved through
    the platform Jacobian and projected with ``N``.

How these are assembled into one torque -- and where that departs from the
printed equations -- is in :class:`CooperativeController` (one agent) and
docs/mobile_control.md; :class:`CooperativeTeam` is the same law batched
over agents for speed.

Pure math: numpy arrays in and out; explicit ``dt``; no clocks, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapbridge.control.adaptive import projected_gradient_step
from hapbridge.control.filters import filtered_rate, low_pass_coefficient_tau
from hapbridge.errors import ConfigError

# --- decoupling --------------------------------------------------------------


def dynamically_consistent_inverse(m: np.ndarray, j: np.ndarray, m_inv: np.ndarray | None = None
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """``J_o = M^{-1} J^T Lambda`` with ``Lambda = (J M^{-1} J^T)^{-1}`` (6.31).

    Parameters
    ----------
    m : ndarray, shape (n, n)
        Reduced inertia ``M_eta`` (symmetric positive definite).
    j : ndarray, shape (k, n)
        Task Jacobian, full row rank.
    m_inv : ndarray, shape (n, n), optional
        ``M^{-1}`` when the caller already has it.

    Returns
    -------
    j_o : ndarray, shape (n, k)
    lam : ndarray, shape (k, k)
        Operational-space inertia ``M_x^o = J_o^T M J_o = Lambda`` (6.35).
    """
    minv_jt = np.linalg.solve(m, j.T) if m_inv is None else m_inv @ j.T
    lam = np.linalg.inv(j @ minv_jt)
    return minv_jt @ lam, lam


def damped_pinv_apply(a: np.ndarray, v: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """``A^T (A A^T + k^2 I)^{-1} v``: the damped least-squares solution of ``A x = v``.

    Used for the platform Jacobian ``J_p`` (2 x n) of a differential-drive base,
    which has rank 1 (the base cannot move sideways): the damped inverse equals
    the Moore-Penrose solution up to ``O(k^2)``, without an SVD per step.

    Parameters
    ----------
    a : ndarray, shape (k, n)
    v : ndarray, shape (k,)
    damping : float
        ``k`` (same unit as ``A``).
    """
    m = a @ a.T
    k2 = damping * damping
    if m.shape == (2, 2):  # the platform case, in closed form (np.linalg.solve costs ~20 us here)
        p, q, r = m[0, 0] + k2, m[0, 1], m[1, 1] + k2
        det = p * r - q * q
        return a.T @ (np.array([r * v[0] - q * v[1], p * v[1] - q * v[0]]) / det)
    m[np.diag_indices_from(m)] += k2
    return a.T @ np.linalg.solve(m, v)


def null_space_projector(j_o: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``N = I - J_o J`` (after (6.32)), shape (n, n)."""
    return np.eye(j.shape[1]) - j_o @ j


def decoupled_torque(m, j, jdot_eta, bias, u_o, u_n, x_dot, f_e=None) -> np.ndarray:
    """The decoupling control input (6.36), shape (n,).

    ``tau = J^T Lambda (u_O - J_dot eta) + (C eta + G) + J^T F_e
    + N^T M (u_N + J_o X_dot)``.

    With the exact model it gives ``X_dd = u_O`` (6.37) and a null-space
    motion driven by ``u_N`` only (6.39).

    Parameters
    ----------
    m : ndarray, shape (n, n)
    j : ndarray, shape (k, n)
    jdot_eta : ndarray, shape (k,)
        ``J_dot eta``.
    bias : ndarray, shape (n,)
        ``C eta + G``.
    u_o : ndarray, shape (k,)
        Operational-space acceleration command (m/s^2).
    u_n : ndarray, shape (n,)
        Null-space acceleration command.
    x_dot : ndarray, shape (k,)
        Operational velocity (the ``J_o X_dot`` term of (6.36)).
    f_e : ndarray, shape (k,), optional
        Known external operational force ``F_e^o``.
    """
    j_o, lam = dynamically_consistent_inverse(m, j)
    n_proj = null_space_projector(j_o, j)
    tau = j.T @ (lam @ (u_o - jdot_eta)) + bias + n_proj.T @ (m @ (u_n + j_o @ x_dot))
    if f_e is not None:
        tau = tau + j.T @ f_e
    return tau


# --- object and load distribution -------------------------------------------


def grasp_matrix(grasp_points_m, yaw: float = 0.0) -> np.ndarray:
    """Grasp matrix of point grasps for the object wrench ``[f_x, f_y, f_z, m_z]`` (6.50).

    Parameters
    ----------
    grasp_points_m : ndarray, shape (N, 3)
        Grasp points in the object frame (m).
    yaw : float
        Object yaw (rad): the points are rotated into the world frame.

    Returns
    -------
    ndarray, shape (4, 3N)
        ``h_o = G h`` with ``h = [f_1, ..., f_N]`` (forces on the object, N).
    """
    r = np.asarray(grasp_points_m, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    rw = np.column_stack((c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1], r[:, 2]))
    n = r.shape[0]
    g = np.zeros((4, 3 * n))
    for i in range(n):
        g[0:3, 3 * i:3 * i + 3] = np.eye(3)
        g[3, 3 * i] = -rw[i, 1]  # m_z = r_x f_y - r_y f_x
        g[3, 3 * i + 1] = rw[i, 0]
    return g


def check_grasp(grasp_points_m, *, key: str = "object.grasp_points_m") -> None:
    """Refuse a grasp whose matrix cannot produce every object wrench (6.51).

    Raises
    ------
    ConfigError
        When ``rank G < 4`` (e.g. one grasp point, or all points on the
        vertical through the centre: no yaw moment).
    """
    g = grasp_matrix(grasp_points_m)
    if np.linalg.matrix_rank(g, tol=1e-9) < 4:
        raise ConfigError(key, np.asarray(grasp_points_m).tolist(),
                          "grasp is singular: the grasp matrix must have rank 4 (fx, fy, fz, mz)")


def object_desired_wrench(mass_kg: float, inertia_kgm2: float, accel_d, gravity_mps2: float) -> np.ndarray:
    """``h_o^d = M_o X_o_dd^d + C_o`` (6.47)/(6.49), shape (4,).

    ``M_o = diag(m, m, m, I)``; ``C_o = [0, 0, m g, 0]`` (weight, no rotation
    about other axes); no environment wrench.
    """
    a = np.asarray(accel_d, dtype=float)
    return np.array([mass_kg * a[0], mass_kg * a[1], mass_kg * (a[2] + gravity_mps2), inertia_kgm2 * a[3]])


def load_distribution(g: np.ndarray, h_o_d: np.ndarray) -> np.ndarray:
    """``h^d = G^+ h_o^d`` (6.51): per-grasp forces with no internal part, shape (3N,)."""
    return np.linalg.pinv(g) @ h_o_d


def force_feedback_reference(x_d_dot, x, x_d, h, h_d, k_a: float, k_b: float) -> np.ndarray:
    """Reference velocity ``v_r = X_d_dot - k_a (X - X_d) - k_b (h - h^d)`` (6.55), shape (k,)."""
    return np.asarray(x_d_dot) - k_a * (np.asarray(x) - np.asarray(x_d)) - k_b * (np.asarray(h) - np.asarray(h_d))


def platform_tracking_velocity(xp_d_dot, xp_d, xp, k_bp: float) -> np.ndarray:
    """Platform reference velocity ``X_p_d_dot + k_bp (X_p_d - X_p)``, shape (2,).

    The velocity-level form of ``u_p = X_p_dd^d + k_pv (X_p_d_dot - X_p_dot)
    + k_bp (X_p^d - X_p)`` (after (6.43)): tracking this velocity with the
    damping ``k_pv`` of the null-space loop gives the same second-order error
    dynamics.
    """
    return np.asarray(xp_d_dot) + k_bp * (np.asarray(xp_d) - np.asarray(xp))


# --- the assembled controller --------------------------------------------------


@dataclass
class CooperativeGains:
    """Gains of chapter 6 (section 6.4 values where the thesis gives them).

    Attributes
    ----------
    k : float
        ``K_i`` (N s/m) on the sliding vector (6.20).
    gamma : float
        ``Gamma_i = gamma I`` (6.22).
    k_a : float
        Position gain (1/s) of the reference velocity (6.55).
    k_b : float
        Force gain (m/(N s)) of (6.55) -- see docs/mobile_control.md for why
        the scenarios do not use the printed 8.
    k_bp : float
        Platform position gain (1/s).
    k_null : float
        Null-space velocity gain (1/s), the ``k_pv`` role.
    sync_gain : float
        Scale of ``tau_sm`` (N s/m); the thesis adds (6.23) with unit weight.
    ref_filter_s : float
        Time constant (s) of the filter on the differentiated reference
        (:func:`~hapbridge.control.filters.filtered_rate`).
    force_filter_s : float
        Time constant (s) of the first-order filter on the measured force
        before it enters (6.55) (0 = raw;
        :func:`~hapbridge.control.filters.low_pass_coefficient_tau`). With a rigid grasp the force
        answers the torque within one step; unfiltered, the loop
        ``torque -> force -> v_r -> torque`` is an algebraic loop.
    """

    k: float = 100.0
    gamma: float = 20.0
    k_a: float = 2.0
    k_b: float = 8.0
    k_bp: float = 1.0
    k_null: float = 5.0
    sync_gain: float = 1.0
    ref_filter_s: float = 0.01
    force_filter_s: float = 0.05


class CooperativeController:
    """Memory of one agent's chapter-6 controller: ``Theta_hat`` and the reference.

    The law (one torque, all terms in the reduced ``eta`` space, n = 4)::

        v_r   = X_ma_d_dot - k_a (X_ma - X_ma^d) - k_b (h - h^d)          (6.55)
        e_x   = J eta - v_r                                              (6.56) delta_i
        eta_r = J_o v_r + N J_p^+ v_p                                    (6.29), (6.31), (6.44)
        s     = eta - eta_r
        tau   = Y(q, eta_r, eta_r_dot) Theta_hat
                - J^T (K e_x - g_sm tau_sm - h^d) - N^T k_null M_hat N s   (6.20), (6.23), (6.51)
        Theta_hat_dot = -Gamma^{-1} Y^T s                                  (6.22)

    ``J_o``, ``N`` use the controller's own (nominal, wrong) inertia ``M_hat``.
    This is (6.20) written in joint space (``tau_eta = J^T tau_x``) with the
    Slotine-Li sliding variable ``s``, whose operational part is ``J s = e_x``,
    and the null-space loop of (6.39)-(6.44) as the ``N``-part of ``s``.

    Parameters
    ----------
    theta_hat0 : ndarray, shape (p,)
    gains : CooperativeGains
    bounds : (ndarray, ndarray), optional
        Projection box for ``Theta_hat``.
    """

    def __init__(self, theta_hat0, gains: CooperativeGains, bounds=None) -> None:
        self.theta_hat = np.array(theta_hat0, dtype=float)
        self.gains = gains
        n = self.theta_hat.size
        self.lower, self.upper = bounds if bounds is not None else (np.full(n, -np.inf), np.full(n, np.inf))
        self.eta_r_prev: np.ndarray | None = None
        self.eta_r_dot: np.ndarray | None = None
        self.e_x = None
        self.h_f = None
        self.v_r = None
        self.s = None

    def sliding(self, *, eta, j, x_ma, x_ma_d, x_ma_d_dot, h, h_d, dt_s: float) -> np.ndarray:
        """First half of a period: reference velocity (6.55) and sliding vector, shape (3,).

        Call this for every agent, share the results (``e_x`` is what the
        agents exchange over the graph, section 6.2), then call :meth:`torque`.

        Parameters
        ----------
        eta : ndarray, shape (n,)
        j : ndarray, shape (3, n)
            End-effector Jacobian in ``eta`` (``X_ma_dot = J eta``).
        x_ma, x_ma_d, x_ma_d_dot : ndarray, shape (3,)
            End-effector position, desired position and velocity (m, m/s).
        h, h_d : ndarray, shape (3,)
            Measured and desired force of the end-effector on the object (N).
        dt_s : float
            Control period (s), for the force filter.
        """
        g = self.gains
        h = np.asarray(h, dtype=float)
        if self.h_f is None or g.force_filter_s <= 0:
            self.h_f = h.copy()
        else:
            self.h_f = self.h_f + low_pass_coefficient_tau(g.force_filter_s, dt_s) * (h - self.h_f)
        self.v_r = force_feedback_reference(x_ma_d_dot, x_ma, x_ma_d, self.h_f, h_d, g.k_a, g.k_b)
        self.e_x = j @ eta - self.v_r
        return self.e_x

    def torque(self, *, eta, j, jp, m_hat, h_d, vp_ref, tau_sm, regressor, dt_s: float,
               m_hat_inv: np.ndarray | None = None) -> np.ndarray:
        """Second half of a period: ``tau_bar`` (n,); updates ``Theta_hat``.

        Parameters
        ----------
        eta : ndarray, shape (n,)
        j : ndarray, shape (3, n)
        jp : ndarray, shape (2, n)
            Platform Jacobian (``X_p_dot = J_p eta``).
        m_hat : ndarray, shape (n, n)
            The controller's inertia estimate (weights ``J_o``).
        h_d : ndarray, shape (3,)
            Desired force on the object (N), fed forward through ``J^T``.
        vp_ref : ndarray, shape (2,)
            Platform reference velocity (tracking or consensus) (m/s).
        tau_sm : ndarray, shape (3,)
            Synchronisation term (6.23) from the neighbours' delayed ``e_x``
            (:func:`hapbridge.control.graph.consensus_term`).
        regressor : callable (xi, xi_dot) -> ndarray, shape (n, p)
            ``Y`` at the current ``q``: ``Y p = M xi_dot + C(q, xi) xi + G``.
        dt_s : float
        m_hat_inv : ndarray, shape (n, n), optional
            ``M_hat^{-1}`` if the caller caches it.
        """
        g = self.gains
        j_o, _ = dynamically_consistent_inverse(m_hat, j, m_hat_inv)
        n_proj = null_space_projector(j_o, j)
        eta_r = j_o @ self.v_r + n_proj @ damped_pinv_apply(jp, vp_ref)
        eta_r_dot = filtered_rate(eta_r, self.eta_r_prev, self.eta_r_dot, dt_s, g.ref_filter_s)
        self.eta_r_prev = eta_r
        self.eta_r_dot = eta_r_dot
        s = eta - eta_r
        self.s = s
        y = regressor(eta_r, eta_r_dot)
        s_null = n_proj @ s
        tau = (y @ self.theta_hat
               - j.T @ (g.k * self.e_x - g.sync_gain * np.asarray(tau_sm) - np.asarray(h_d))
               - n_proj.T @ (g.k_null * (m_hat @ s_null)))
        self.theta_hat = projected_gradient_step(self.theta_hat, y, s, 1.0 / g.gamma, dt_s, self.lower, self.upper)
        return tau


def _inv3(a: np.ndarray) -> np.ndarray:
    """Inverses of a stack of 3 x 3 matrices (N, 3, 3) by the adjugate, on Python floats.

    For a handful of well-conditioned ``J M^-1 J^T`` (6.31) this is several us
    cheaper than :func:`numpy.linalg.inv` (its wrapper and error-state set-up
    dominate at this size); results agree to rounding.

    Raises
    ------
    numpy.linalg.LinAlgError
        A matrix is exactly singular (as :func:`numpy.linalg.inv`).
    """
    out = []
    for a0, a1, a2, a3, a4, a5, a6, a7, a8 in a.reshape(-1, 9).tolist():
        c0, c1, c2 = a4 * a8 - a5 * a7, a5 * a6 - a3 * a8, a3 * a7 - a4 * a6
        det = a0 * c0 + a1 * c1 + a2 * c2
        if det == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        r = 1.0 / det
        out += (c0 * r, (a2 * a7 - a1 * a8) * r, (a1 * a5 - a2 * a4) * r,
                c1 * r, (a0 * a8 - a2 * a6) * r, (a2 * a3 - a0 * a5) * r,
                c2 * r, (a1 * a6 - a0 * a7) * r, (a0 * a4 - a1 * a3) * r)
    return np.array(out).reshape(a.shape)


class CooperativeTeam:
    """The :class:`CooperativeController` law for ``N`` agents at once (batched numpy).

    Same equations, same memory, one set of stacked arrays: every per-agent
    matrix product becomes one batched ``matmul`` (the 3 x 3 inverse of
    (6.31) one batched ``inv``), which removes most of the per-call overhead
    that dominates small-matrix numpy. ``tests/control/test_cooperative_laws.py``
    checks that it reproduces ``N`` independent :class:`CooperativeController`
    step by step.
    Each agent still uses only its own signals and its neighbours' delayed
    ``e_x`` (passed in as ``tau_sm``); batching is a computational device.

    Parameters
    ----------
    theta_hat0 : ndarray, shape (N, p)
    gains : CooperativeGains
        Shared by the agents.
    bounds : (ndarray, ndarray), shape (p,) each, optional
        Projection box.
    """

    def __init__(self, theta_hat0, gains: CooperativeGains, bounds=None) -> None:
        self.theta_hat = np.array(theta_hat0, dtype=float)
        self.gains = gains
        p = self.theta_hat.shape[1]
        self.lower, self.upper = bounds if bounds is not None else (np.full(p, -np.inf), np.full(p, np.inf))
        self.h_f = None
        self.v_r = None
        self.e_x = None
        self.s = None
        self.eta_r_prev = None
        self.eta_r_dot = None

    def sliding(self, *, eta, j, x_ma, x_ma_d, x_ma_d_dot, h, h_d, dt_s: float) -> np.ndarray:
        """Batched :meth:`CooperativeController.sliding`; shapes with a leading N. Returns ``e_x`` (N, 3)."""
        g = self.gains
        h = np.asarray(h, dtype=float)
        if self.h_f is None or g.force_filter_s <= 0:
            self.h_f = h.copy()
        else:
            self.h_f = self.h_f + low_pass_coefficient_tau(g.force_filter_s, dt_s) * (h - self.h_f)
        self.v_r = x_ma_d_dot - g.k_a * (x_ma - x_ma_d) - g.k_b * (self.h_f - h_d)          # (6.55)
        self.e_x = np.matmul(j, eta[:, :, None])[:, :, 0] - self.v_r
        return self.e_x

    def torque(self, *, eta, j, jp, m_hat, m_hat_inv, h_d, vp_ref, tau_sm, regressor, dt_s: float) -> np.ndarray:
        """Batched :meth:`CooperativeController.torque`; returns ``tau_bar`` (N, n).

        Parameters
        ----------
        eta : (N, n); j : (N, 3, n); jp : (N, 2, n); m_hat, m_hat_inv : (N, n, n);
        h_d : (N, 3); vp_ref : (N, 2); tau_sm : (N, 3)
        regressor : callable (xi (N, n), xi_dot (N, n)) -> ndarray (N, n, p)
        dt_s : float
        """
        g = self.gains
        jt = j.transpose(0, 2, 1)
        j_o, n_proj = batched_null_space(j, m_hat_inv)                    # (6.31), N = I - J_o J
        zeta = batched_platform_inverse(jp, vp_ref)                      # J_p^+ v_p
        eta_r = (np.matmul(j_o, self.v_r[:, :, None]) + np.matmul(n_proj, zeta[:, :, None]))[:, :, 0]
        eta_r_dot = filtered_rate(eta_r, self.eta_r_prev, self.eta_r_dot, dt_s, g.ref_filter_s)
        self.eta_r_prev = eta_r
        self.eta_r_dot = eta_r_dot
        s = eta - eta_r
        self.s = s
        y = regressor(eta_r, eta_r_dot)                          # (N, n, p)
        force = g.k * self.e_x - g.sync_gain * tau_sm - h_d
        null = batched_null_space_inertia(n_proj, m_hat, s)
        tau = np.matmul(y, self.theta_hat[:, :, None])[:, :, 0] - np.matmul(jt, force[:, :, None])[:, :, 0] \
            - g.k_null * null
        grad = np.matmul(s[:, None, :], y)[:, 0, :]              # Y^T s
        self.theta_hat = np.minimum(np.maximum(self.theta_hat - (dt_s / g.gamma) * grad, self.lower), self.upper)
        return tau


_EYES: dict = {}


def _eye(n: int) -> np.ndarray:
    """A cached read-only identity (n, n)."""
    e = _EYES.get(n)
    if e is None:
        e = _EYES[n] = np.eye(n)
        e.flags.writeable = False
    return e


def batched_null_space(j: np.ndarray, m_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dynamically_consistent_inverse` and :func:`null_space_projector` of N agents at once.

    ``J_o = M^{-1} J^T (J M^{-1} J^T)^{-1}`` (6.31) and ``N = I - J_o J``, with
    the 3 x 3 inverse by the adjugate (:func:`_inv3`): the task is the
    end-effector position (k = 3).

    Parameters
    ----------
    j : ndarray, shape (N, 3, n)
        Task Jacobians.
    m_inv : ndarray, shape (N, n, n)
        Inverse inertias (the controller's estimate).

    Returns
    -------
    j_o : ndarray, shape (N, n, 3)
    n_proj : ndarray, shape (N, n, n)
    """
    minv_jt = np.matmul(m_inv, j.transpose(0, 2, 1))                 # (N, n, 3)
    lam = _inv3(np.matmul(j, minv_jt))                                # (N, 3, 3)
    j_o = np.matmul(minv_jt, lam)                                     # (6.31)
    return j_o, _eye(j.shape[2]) - np.matmul(j_o, j)


def batched_platform_inverse(jp: np.ndarray, vp: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """:func:`damped_pinv_apply` of N platform Jacobians at once: ``J_p^T (J_p J_p^T + k^2 I)^{-1} v_p``.

    The closed form of the 2 x 2 Gram matrix on Python floats (a handful of
    agents; ``J_p`` is 2 x 4).

    Parameters
    ----------
    jp : ndarray, shape (N, 2, 4)
    vp : ndarray, shape (N, 2)
        Platform reference velocities (m/s).
    damping : float
        ``k``.

    Returns
    -------
    ndarray, shape (N, 4)
    """
    return np.array(platform_inverse_rows(jp.tolist(), vp.tolist(), damping))


def platform_inverse_rows(jp: list, vp: list, damping: float = 1e-3) -> list[tuple[float, ...]]:
    """:func:`batched_platform_inverse` on nested Python floats (``jp`` (N, 2, 4), ``vp`` (N, 2))
    for callers that go on with floats; the same numbers, N tuples of 4."""
    k2 = damping * damping
    zeta = []
    for ((a0, a1, a2, a3), (b0, b1, b2, b3)), (v0, v1) in zip(jp, vp):
        a = a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + k2
        b = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
        c = b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3 + k2
        det = a * c - b * b
        w0, w1 = (c * v0 - b * v1) / det, (a * v1 - b * v0) / det
        zeta.append((a0 * w0 + b0 * w1, a1 * w0 + b1 * w1, a2 * w0 + b2 * w1, a3 * w0 + b3 * w1))
    return zeta


def batched_null_space_inertia(n_proj: np.ndarray, m: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``N^T M N s`` of N agents, shape (N, n): the null-space part of a velocity
    error weighted by the inertia (the ``k_null`` term of (6.39)-(6.44)).

    Parameters
    ----------
    n_proj : ndarray, shape (N, n, n)
    m : ndarray, shape (N, n, n)
    s : ndarray, shape (N, n)
    """
    return np.matmul(n_proj.transpose(0, 2, 1), np.matmul(m, np.matmul(n_proj, s[:, :, None])))[:, :, 0]




def null_space_inertia_along(m_d: list, s) -> list[list[float]]:
    """``N^T M N s`` of N agents whose task has the one-dimensional null space ``span(d)``.

    When ``null(J) = span(d)``, the dynamically consistent projector of (6.31)
    is the ``M``-orthogonal projection onto ``d``, ``N = d (d^T M d)^{-1} d^T M``,
    so ``N^T M N s = M d (d^T M s) / (d^T M d)``: the value of
    :func:`batched_null_space_inertia` without the inverse of ``J M^{-1} J^T``
    (tested equal). For the mobile manipulators of chapters 5-7 the
    end-effector task's null space is ``d = [0, 1, -1, 0]`` (turn the base,
    counter-turn the arm) wherever ``cos theta_1 != 0``; callers check
    ``J d = 0`` (:func:`is_null_direction`).

    Parameters
    ----------
    m_d : list of (list of float, float), length N
        ``(M d, d^T M d)`` per agent (:func:`inertia_along`; ``M`` changes slowly, callers cache it).
    s : (N, n) nested sequence or ndarray

    Returns
    -------
    list of list of float, shape (N, n)
    """
    out = []
    for (md, dmd), si in zip(m_d, s.tolist() if isinstance(s, np.ndarray) else s):
        c = sum(a * b for a, b in zip(md, si)) / dmd
        out.append([c * a for a in md])
    return out


def inertia_along(m: np.ndarray, d: tuple[float, ...]) -> list[tuple[list[float], float]]:
    """``(M d, d^T M d)`` of N agents (``m`` (N, n, n)), for :func:`null_space_inertia_along`."""
    out = []
    for md in np.matmul(m, np.asarray(d, dtype=float)).tolist():
        out.append((md, sum(a * b for a, b in zip(d, md))))
    return out


def is_null_direction(j: np.ndarray, d: tuple[float, ...], tol: float = 1e-12) -> bool:
    """True when ``|J_i d| <= tol`` (every entry, m/s per unit) for every agent."""
    return max(abs(x) for x in np.matmul(j, np.asarray(d, dtype=float)).ravel().tolist()) <= tol
