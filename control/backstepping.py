"""Two-stage adaptive backstepping for a nonholonomic mobile manipulator (chapter 5).

Stage 1 (kinematic, (5.11)-(5.25)): the output
``Psi = [x_dot, y_dot, x_EE, y_EE, z_EE]`` of one robot has the "decoupling
matrix" ``Delta = d f / d q H(q)`` (5.18), shape (5, 4) for ``eta = [alpha,
q_a_dot]``. The virtual velocity is

    eta_c = Delta^+ (r)        with   Delta^+ = Delta^T (Delta Delta^T + k^2 I)^{-1}   (5.23), (5.25)

Deviation (see docs/mobile_control.md): the printed
``Psi_dot_d + K e`` mixes velocity and position rows -- the first two entries
of ``Psi`` are already velocities. The target used here is

    r = [x_d_dot, y_d_dot,  p_d_dot + K (p_d - p)]

i.e. the base rows are velocity targets and the end-effector rows are the
position-tracking law of (5.23).

Heading task (our addition, off by default; docs/mobile_control.md). In
``eta = [v, omega, theta_1_dot, theta_2_dot]`` the base rows of ``Delta`` are
``[cos theta_b, 0, 0, 0]`` and ``[sin theta_b, 0, 0, 0]``, and ``omega`` and
``theta_1_dot`` enter the end-effector rows only as their sum: ``Delta`` has
rank 3 and its null space is ``[0, 1, -1, 0]`` (turn the base, counter-turn
the arm). The minimum-norm DLS solution has no component along it, so
``omega = theta_1_dot`` at every instant and the heading is never steered
towards the desired direction of travel. With a gain ``k_theta > 0`` the
kinematic stage adds the null-space component that sets

    omega_c = theta_d_dot + k_theta wrap(theta_d - theta_b),   theta_d = atan2(y_d_dot, x_d_dot)

which leaves ``Delta eta_c`` (every printed row) unchanged.

Stage 2 (adaptive torque, (5.27)-(5.38)): with ``eta_e = eta - eta_c`` (5.28)

    tau_bar   = Y(q, q_dot, eta_c, eta_c_dot) p_hat - K_1 eta_e          (5.35), (5.38)
    p_hat_dot = -Gamma^{-1} Y^T eta_e                                  (5.38)

where ``Y p = M_bar eta_c_dot + C_bar eta_c + G_bar`` (property 3, (4.30)).
``eta_c_dot`` is not available in closed form through the damped inverse; it is
the backward difference of ``eta_c`` over the explicit step ``dt``, smoothed by
a first-order filter of time constant ``eta_c_filter_s``
(:func:`~hapbridge.control.filters.filtered_rate`; 0 = raw difference).

Pure math: numpy arrays in, numpy arrays out; no clocks, explicit ``dt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hapbridge.control.adaptive import projected_gradient_step
from hapbridge.control.filters import filtered_rate


def kinematic_target(base_vel_d, p_ee_d, p_ee_d_dot, p_ee, gain: float,
                     max_correction_mps: float | None = None) -> np.ndarray:
    """The corrected right-hand side of (5.23), shape (5,).

    ``r = [x_d_dot, y_d_dot, p_d_dot + sat(K (p_d - p))]`` (m/s).

    Parameters
    ----------
    base_vel_d : ndarray, shape (2,)
        Desired base velocity (m/s).
    p_ee_d, p_ee_d_dot, p_ee : ndarray, shape (3,)
        Desired end-effector position (m), its velocity (m/s) and the actual
        position (m).
    gain : float
        ``K`` (1/s).
    max_correction_mps : float, optional
        Norm bound on the correction ``K (p_d - p)`` (m/s); ``None`` = none
        (exactly (5.23)). With ``K = 250`` and a metre of initial error the
        unbounded term asks for hundreds of m/s (see docs/mobile_control.md).
    """
    corr = gain * (np.asarray(p_ee_d, float) - np.asarray(p_ee, float))
    if max_correction_mps is not None:
        n = float(np.linalg.norm(corr))
        if n > max_correction_mps:
            corr *= max_correction_mps / n
    return np.concatenate((np.asarray(base_vel_d, float), np.asarray(p_ee_d_dot, float) + corr))


def kinematic_control(delta: np.ndarray, target: np.ndarray, damping: float) -> np.ndarray:
    """Virtual velocity ``eta_c = Delta^+ r`` (5.23) with the damped least-squares
    inverse ``Delta^+ = Delta^T (Delta Delta^T + k^2 I)^{-1}`` (5.25), without forming it.

    Parameters
    ----------
    delta : ndarray, shape (m, n_eta)
        ``Delta(q)`` (5.18).
    target : ndarray, shape (m,)
        :func:`kinematic_target`.
    damping : float
        ``k`` (same unit as the entries of ``Delta``); ``k = 0`` gives the
        Moore-Penrose right inverse when ``Delta`` has full row rank.

    Returns
    -------
    ndarray, shape (n_eta,)
    """
    m = delta.shape[0]
    a = delta @ delta.T + (damping * damping) * np.eye(m)
    return delta.T @ np.linalg.solve(a, target)


def wrap_angle(a_rad: float) -> float:
    """Angle wrapped to ``[-pi, pi)`` (rad)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def heading_rate_target(base_vel_d, base_acc_d, theta_b_rad: float, gain_per_s: float,
                        min_speed_mps: float = 1e-6) -> float:
    """Yaw-rate target of the heading task, ``omega_c`` (rad/s).

    ``theta_d = atan2(y_d_dot, x_d_dot)``, ``theta_d_dot = (x_d_dot y_d_ddot -
    y_d_dot x_d_ddot) / (x_d_dot^2 + y_d_dot^2)`` and
    ``omega_c = theta_d_dot + k_theta wrap(theta_d - theta_b)``. Not in the thesis
    (see the module docstring and docs/mobile_control.md).

    Parameters
    ----------
    base_vel_d, base_acc_d : array_like, shape (2,)
        Desired base velocity (m/s) and acceleration (m/s^2).
    theta_b_rad : float
        Measured base heading (rad).
    gain_per_s : float
        ``k_theta`` (1/s), >= 0.
    min_speed_mps : float
        Below this desired speed the direction of travel is undefined: the
        target is 0 (hold the heading).
    """
    xd, yd = float(base_vel_d[0]), float(base_vel_d[1])
    sq = xd * xd + yd * yd
    if sq < min_speed_mps * min_speed_mps:
        return 0.0
    theta_d_dot = (xd * float(base_acc_d[1]) - yd * float(base_acc_d[0])) / sq
    return theta_d_dot + gain_per_s * wrap_angle(math.atan2(yd, xd) - theta_b_rad)


def set_rate_in_null_space(delta: np.ndarray, eta_c: np.ndarray, rate_target: float, index: int = 1,
                           rel_tol: float = 1e-9) -> np.ndarray:
    """Smallest change of ``eta_c`` inside ``null(Delta)`` that makes ``eta_c[index] = rate_target``.

    ``eta_c + N z`` with ``N`` an orthonormal basis of the null space of
    ``Delta`` (from its SVD, singular values below ``rel_tol * s_max`` count as
    zero) and ``z`` the minimum-norm solution of ``(N z)[index] = rate_target -
    eta_c[index]``. ``Delta eta_c`` is unchanged, so every row of (5.23) gets
    the same velocity as without the heading task. If the null space has no
    component along ``index`` the rate cannot be set without disturbing the
    rows, and ``eta_c`` is returned unchanged.

    Parameters
    ----------
    delta : ndarray, shape (m, n)
        ``Delta(q)`` (5.18).
    eta_c : ndarray, shape (n,)
        Output of :func:`kinematic_control`.
    rate_target : float
        Wanted ``eta_c[index]`` (for ``index = 1``: ``omega``, rad/s).

    Returns
    -------
    ndarray, shape (n,)
    """
    _, s, vt = np.linalg.svd(delta)
    rank = int(np.sum(s > rel_tol * s[0])) if s.size and s[0] > 0 else 0
    null = vt[rank:]                             # (n - rank, n), orthonormal rows
    c = null[:, index]
    cc = float(c @ c)
    if cc < 1e-12:
        return eta_c
    return eta_c + null.T @ (c * ((rate_target - float(eta_c[index])) / cc))


#: ``[v, omega, theta_1_dot, theta_2_dot]`` direction that turns the base and
#: counter-turns the first arm joint: in the null space of ``Delta`` (5.18) of
#: :class:`~hapbridge.models.mobile.MobileManipulatorModel` at every ``q``
#: (tests/control/test_cooperative_laws.py checks ``Delta @ TURN_COUNTER_TURN == 0``).
TURN_COUNTER_TURN = np.array([0.0, 1.0, -1.0, 0.0])


def set_rate_along(delta: np.ndarray, eta_c: np.ndarray, rate_target: float, direction: np.ndarray,
                   index: int = 1, atol: float = 1e-12) -> np.ndarray:
    """:func:`set_rate_in_null_space` for a null direction known in closed form.

    ``eta_c + d (rate_target - eta_c[index]) / d[index]``: the smallest change
    along ``d`` that sets ``eta_c[index]``. When ``null(Delta)`` is exactly
    ``span(d)`` (rank-3 ``Delta`` of (5.18) and ``d = TURN_COUNTER_TURN``) this
    is the same vector as the SVD route, without the SVD (~17 us). If ``Delta d``
    is not zero (``max |Delta d| > atol * max |Delta|``, i.e. ``d`` is not a
    null direction of this ``Delta``) or ``d[index] = 0``, it falls back to
    :func:`set_rate_in_null_space`.

    Parameters
    ----------
    delta : ndarray, shape (m, n)
        ``Delta(q)`` (5.18).
    eta_c : ndarray, shape (n,)
    rate_target : float
        Wanted ``eta_c[index]`` (rad/s for ``index = 1``).
    direction : ndarray, shape (n,)
        Candidate null direction ``d``.

    Returns
    -------
    ndarray, shape (n,)
    """
    d_index = float(direction[index])
    scale = float(np.abs(delta).max()) if delta.size else 0.0
    if d_index == 0.0 or float(np.abs(delta @ direction).max()) > atol * max(scale, 1.0):
        return set_rate_in_null_space(delta, eta_c, rate_target, index=index)
    return eta_c + direction * ((rate_target - float(eta_c[index])) / d_index)


@dataclass
class BacksteppingGains:
    """Gains of chapter 5 (section 5.3 values as defaults).

    Attributes
    ----------
    damping : float
        DLS damping ``k`` (5.25).
    kinematic_gain : float
        ``K`` (1/s) in (5.23).
    k1 : float
        ``K_1 = k1 I`` (N s/m, N m s/rad) in (5.35).
    gamma : float
        ``Gamma = gamma I`` in (5.38) (the law uses ``Gamma^{-1}``).
    eta_c_filter_s : float
        Time constant (s) of the filter on the differentiated ``eta_c``
        (0 = the raw difference).
    heading_gain_per_s : float
        ``k_theta`` (1/s) of the heading task (not in the thesis); 0 = off,
        i.e. exactly the printed kinematic stage (5.23)/(5.25).
    """

    damping: float = 1.01
    kinematic_gain: float = 250.0
    k1: float = 80.0
    gamma: float = 10.0
    eta_c_filter_s: float = 0.05
    heading_gain_per_s: float = 0.0


class BacksteppingController:
    """Memory of the chapter-5 controller for one robot: ``p_hat`` and ``eta_c``.

    Parameters
    ----------
    p_hat0 : ndarray, shape (p,)
        Initial (wrong) parameter estimate.
    gains : BacksteppingGains
    bounds : (ndarray, ndarray), optional
        Projection box for ``p_hat`` (see :mod:`hapbridge.control.adaptive`);
        default unbounded, i.e. exactly (5.38).
    """

    def __init__(self, p_hat0, gains: BacksteppingGains, bounds=None) -> None:
        self.p_hat = np.array(p_hat0, dtype=float)
        self.gains = gains
        n = self.p_hat.size
        self.lower, self.upper = bounds if bounds is not None else (np.full(n, -np.inf), np.full(n, np.inf))
        self.eta_c_prev: np.ndarray | None = None
        self.eta_c_dot = None
        self.eta_c = None
        self.eta_e = None

    def step(self, *, delta: np.ndarray, target: np.ndarray, eta: np.ndarray,
             regressor: Callable[[np.ndarray, np.ndarray], np.ndarray], dt_s: float,
             omega_target: float | None = None) -> np.ndarray:
        """One control period: returns ``tau_bar`` (n_eta,) and updates ``p_hat``.

        Parameters
        ----------
        delta : ndarray, shape (5, n_eta)
            ``Delta(q)`` (5.18).
        target : ndarray, shape (5,)
            :func:`kinematic_target`.
        eta : ndarray, shape (n_eta,)
            Measured reduced velocity ``[alpha, q_a_dot]``.
        regressor : callable (xi, xi_dot) -> ndarray, shape (n_eta, p)
            ``Y`` at the current ``(q, q_dot)`` such that ``Y p = M_bar xi_dot
            + C_bar xi + G_bar``.
        dt_s : float
            Control period (s).
        omega_target : float, optional
            Yaw rate (rad/s) set in the null space of ``Delta``
            (:func:`heading_rate_target`; :func:`set_rate_along` with the
            closed-form null direction ``TURN_COUNTER_TURN``);
            ``None`` = the printed kinematic stage.
        """
        g = self.gains
        eta_c = kinematic_control(delta, target, g.damping)
        if omega_target is not None:
            eta_c = set_rate_along(delta, eta_c, omega_target, TURN_COUNTER_TURN, index=1)
        eta_c_dot = filtered_rate(eta_c, self.eta_c_prev, self.eta_c_dot, dt_s, g.eta_c_filter_s)
        self.eta_c_prev = eta_c
        self.eta_c = eta_c
        self.eta_c_dot = eta_c_dot
        eta_e = eta - eta_c
        self.eta_e = eta_e
        y = regressor(eta_c, eta_c_dot)
        tau = y @ self.p_hat - g.k1 * eta_e
        self.p_hat = projected_gradient_step(self.p_hat, y, eta_e, 1.0 / g.gamma, dt_s, self.lower, self.upper)
        return tau
