"""Master side of the chapter-7 scheme: the planar arm's model, the target impedance
(7.40) and the adaptive robust master law (7.42)-(7.46).

The master (section 7.3) is a 2-link planar arm in a vertical plane:
joint angles ``q = [q1, q2]`` (``q1`` from the horizontal ``x`` axis, ``q2``
relative to link 1, counter-clockwise), gravity along ``-y``, link lengths
``L1, L2``, centres of mass at ``lc1, lc2`` on the links. Its Cartesian
dynamics (7.2)::

    M_c x_dd + C_c x_d + G_c = u_mc + F_hc,   M_c = J^-T M J^-1, C_c = J^-T (C - M J^-1 J_dot) J^-1, G_c = J^-T G

with the joint terms of the standard 2-link arm (``h = -m2 L1 lc2 sin q2``)::

    M = [[m1 lc1^2 + I1 + m2 (L1^2 + lc2^2 + 2 L1 lc2 cos q2) + I2,  m2 (lc2^2 + L1 lc2 cos q2) + I2],
         [m2 (lc2^2 + L1 lc2 cos q2) + I2,                            m2 lc2^2 + I2]]
    C = [[h q2_dot, h (q1_dot + q2_dot)], [-h q1_dot, 0]]            (M_dot - 2 C skew, property 3)
    G = [(m1 lc1 + m2 L1) g cos q1 + m2 lc2 g cos(q1 + q2),  m2 lc2 g cos(q1 + q2)]

Property 2 (7.27) with the geometry known and ``theta_m = [m1, m2, I1, I2]``
(kg, kg, kg m^2, kg m^2; it fits the four entries of ``Gamma_m``)::

    M_c x_r_dd + C_c x_r_d + G_c = J^-T Y(q, q_dot, q_r_dot, q_r_dd) theta_m = phi_m^T theta_m,
    q_r_dot = J^-1 x_r_d,   q_r_dd = J^-1 (x_r_dd - J_dot q_r_dot).

All on Python floats (2 x 2 and 2 x 4 matrices): no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hapbridge.control.arc.projection import project_componentwise, projected_step
from hapbridge.control.arc.robust import robust_gain
from hapbridge.errors import ConfigError

__all__ = ["PlanarArm", "TargetImpedance", "MasterARC", "CartesianMasterARC", "SIGNS"]

SIGNS = ("corrected", "printed")


@dataclass(frozen=True)
class PlanarArm:
    """Geometry of the 2-link master arm (known to the controller; masses and inertias are not).

    Attributes
    ----------
    link1_length_m, link2_length_m : float
        ``L1``, ``L2`` (section 7.3: 0.1 m each).
    link1_com_m, link2_com_m : float
        ``lc1``, ``lc2`` (0.05 m each).
    gravity_mps2 : float
        ``g`` (9.8).
    elbow : float
        +1 or -1: the sign of ``sin q2`` of the working branch of the inverse kinematics.
    """

    link1_length_m: float = 0.1
    link2_length_m: float = 0.1
    link1_com_m: float = 0.05
    link2_com_m: float = 0.05
    gravity_mps2: float = 9.8
    elbow: float = 1.0

    def forward(self, q: Sequence[float]) -> tuple[float, float]:
        """End-effector position ``(x, y)`` (m) in the arm's base frame."""
        l1, l2 = self.link1_length_m, self.link2_length_m
        return (l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]), l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1]))

    def inverse(self, x: float, y: float) -> tuple[float, float]:
        """Joint angles of the end-effector position ``(x, y)`` on the ``elbow`` branch.

        Raises
        ------
        ValueError
            When the point is out of reach (the arm cannot be there).
        """
        l1, l2 = self.link1_length_m, self.link2_length_m
        c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 <= c2 <= 1.0:
            raise ValueError(f"point ({x:.4g}, {y:.4g}) m is out of the arm's reach")
        s2 = self.elbow * math.sqrt(1.0 - c2 * c2)
        q2 = math.atan2(s2, c2)
        return math.atan2(y, x) - math.atan2(l2 * s2, l1 + l2 * c2), q2

    def jacobian(self, q: Sequence[float]) -> tuple[float, float, float, float]:
        """``J = dx/dq`` as ``(j11, j12, j21, j22)`` (m/rad)."""
        l1, l2 = self.link1_length_m, self.link2_length_m
        s1, c1 = math.sin(q[0]), math.cos(q[0])
        s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
        return (-l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12)

    def joint_regressor(self, q: Sequence[float], qd: Sequence[float], a: Sequence[float],
                        b: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``Y`` (2 x 4) with ``Y theta_m = M(q) b + C(q, q_dot) a + G(q)``, property 2 in joint space.

        Parameters
        ----------
        q, qd : sequence of float, shape (2,)
            Joint angles (rad) and rates (rad/s).
        a, b : sequence of float, shape (2,)
            The vectors multiplying ``C`` and ``M`` (``q_r_dot`` and ``q_r_dd``).

        Returns
        -------
        (row1, row2) : tuples of 4 floats, columns ``[m1, m2, I1, I2]``
        """
        l1, lc1, lc2, g = self.link1_length_m, self.link1_com_m, self.link2_com_m, self.gravity_mps2
        c1, c2, s2 = math.cos(q[0]), math.cos(q[1]), math.sin(q[1])
        c12 = math.cos(q[0] + q[1])
        hs = l1 * lc2 * s2                      # -h / m2
        b1, b2 = b
        a1, a2 = a
        m2_row1 = ((l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2) * b1 + (lc2 * lc2 + l1 * lc2 * c2) * b2
                   - hs * (qd[1] * a1 + (qd[0] + qd[1]) * a2) + l1 * g * c1 + lc2 * g * c12)
        m2_row2 = (lc2 * lc2 + l1 * lc2 * c2) * b1 + lc2 * lc2 * b2 + hs * qd[0] * a1 + lc2 * g * c12
        return ((lc1 * lc1 * b1 + lc1 * g * c1, m2_row1, b1, b1 + b2),
                (0.0, m2_row2, 0.0, b1 + b2))

    def joint_inertia(self, q: Sequence[float], theta_m: Sequence[float]) -> tuple[float, float, float]:
        """``M(q)`` as ``(M11, M12, M22)`` (kg m^2) for ``theta_m = [m1, m2, I1, I2]``."""
        m1, m2, i1, i2 = theta_m
        l1, lc1, lc2 = self.link1_length_m, self.link1_com_m, self.link2_com_m
        c2 = math.cos(q[1])
        return (m1 * lc1 * lc1 + i1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2) + i2,
                m2 * (lc2 * lc2 + l1 * lc2 * c2) + i2, m2 * lc2 * lc2 + i2)

    def cartesian_inertia(self, q: Sequence[float], theta_m: Sequence[float]) -> tuple[float, float, float]:
        """``M_c = J^-T M J^-1`` (7.2) as ``(Mc11, Mc12, Mc22)`` (kg)."""
        m11, m12, m22 = self.joint_inertia(q, theta_m)
        j11, j12, j21, j22 = self.jacobian(q)
        det = j11 * j22 - j12 * j21
        # J^-1 = [[j22, -j12], [-j21, j11]] / det; M_c = J^-T M J^-1
        i11, i12, i21, i22 = j22 / det, -j12 / det, -j21 / det, j11 / det
        a11 = m11 * i11 + m12 * i21
        a12 = m11 * i12 + m12 * i22
        a21 = m12 * i11 + m22 * i21
        a22 = m12 * i12 + m22 * i22
        return (i11 * a11 + i21 * a21, i11 * a12 + i21 * a22, i12 * a12 + i22 * a22)


class TargetImpedance:
    """The desired master trajectory (7.40)::

        M_d x_md_dd + C_d x_md_d + G_d = L^-T F_hc - k_f F_env

    with ``F_env = theta_e_hat(t - T)^T phi_e(k_m x_md, k_m x_md_dot)`` in the
    ARC scheme (:func:`~hapbridge.control.arc.estimator.predict_force` on the
    target state) or the delayed measured force in the force-feedback
    baseline. ``L = I`` (the 2-D task spaces coincide, docs/arc.md), so
    ``x_mdt = Phi_o^-1(x_md) = x_md`` (7.41). Per axis, diagonal ``M_d``,
    ``C_d``; integrated by semi-implicit Euler.

    Parameters
    ----------
    mass_kg, damping_ns_per_m, gravity_n : sequence of float, shape (2,)
        ``M_d`` (> 0), ``C_d``, ``G_d``.
    k_f : float
        Force scale object -> master.
    x0_m : sequence of float, shape (2,)
        Initial target (m, from the master's home).

    Attributes
    ----------
    x, v : list of float, shape (2,)
        Target position (m) and velocity (m/s) now.
    """

    def __init__(self, mass_kg: Sequence[float], damping_ns_per_m: Sequence[float], gravity_n: Sequence[float],
                 k_f: float, x0_m: Sequence[float] = (0.0, 0.0)) -> None:
        if any(not (math.isfinite(m) and m > 0) for m in mass_kg):
            raise ConfigError("target.mass_kg", list(mass_kg), "must be 2 finite numbers > 0")
        self.m = [float(x) for x in mass_kg]
        self.c = [float(x) for x in damping_ns_per_m]
        self.g = [float(x) for x in gravity_n]
        self.k_f = float(k_f)
        self.x = [float(x) for x in x0_m]
        self.v = [0.0, 0.0]

    def step(self, f_h_n: Sequence[float], env_force_n: Sequence[float], dt_s: float
             ) -> tuple[list[float], list[float], list[float]]:
        """The target at the start of the step, then advance it by ``dt_s``.

        Parameters
        ----------
        f_h_n : sequence of float, shape (2,)
            Measured operator force ``F_hc`` (N).
        env_force_n : sequence of float, shape (2,)
            ``F_env`` at the current target state (N, object scale).
        dt_s : float

        Returns
        -------
        x_md, x_md_dot, x_md_dd : list of float, shape (2,)
            Position, velocity and acceleration of (7.40) at the start of the step.
        """
        x, v = self.x, self.v
        acc = [(f_h_n[i] - self.k_f * env_force_n[i] - self.c[i] * v[i] - self.g[i]) / self.m[i] for i in range(2)]
        vn = [v[i] + dt_s * acc[i] for i in range(2)]
        self.x = [x[i] + dt_s * vn[i] for i in range(2)]
        self.v = vn
        return x, v, acc


class MasterARC:
    """Adaptive robust master law (7.42)-(7.46), one period at a time.

    ::

        e_m = x_m - x_md,  s_m = e_m_dot + k_m1 e_m,  x_r_d = x_md_d - k_m1 e_m,  x_r_dd = x_md_dd - k_m1 e_m_dot
        u_mc = phi_m^T theta_m_hat - F_hc + u_f - K_p s_m                                      (7.44)
        theta_m_hat_dot = P(-Gamma_m phi_m s_m)                 (sign-corrected (7.44), docs/arc.md)
        u_f = -k s_m,  k = min(h^2 / (4 sigma_m), k_max),  h = ||phi_m|| ||theta_max - theta_min||  (7.46)

    With ``theta_tilde = theta_hat - theta`` the closed loop is (7.45)
    ``M_c s_dot + C_c s = -K_p s + u_f + phi^T theta_tilde``, and
    ``V = 1/2 s^T M_c s + 1/2 theta_tilde^T Gamma^-1 theta_tilde`` decreases
    only with the minus sign in the adaptation; the printed (7.44)
    (``sign = "printed"``, ``+Gamma_m phi_m s_m``) drives ``theta_tilde`` away (tested).

    Parameters
    ----------
    arm : PlanarArm
        Known geometry.
    home_q_rad : sequence of float, shape (2,)
        Joint angles of the master's home; positions are measured from its
        end-effector position there.
    theta0, lower, upper : sequence of float, shape (4,)
        ``[m1, m2, I1, I2]`` initial estimate and box (kg, kg, kg m^2, kg m^2).
    adaptation_gain : sequence of float, shape (4,)
        ``diag(Gamma_m)``.
    k_m1_per_s, k_p_ns_per_m : sequence of float, shape (2,)
        ``diag(k_m1)`` (1/s), ``diag(K_p)`` (N s/m).
    robust_sigma_w : float
        ``sigma_m`` (W).
    robust_gain_max_ns_per_m : float
        Cap on the robust damping ``k``.
    sign : str
        ``"corrected"`` (default) or ``"printed"``.

    Attributes
    ----------
    theta : list of float, shape (4,)
    s : list of float, shape (2,)
        ``s_m`` of the last step (m/s).
    robust_gain : float
        ``k`` of the last step (N s/m).
    capped_steps : int
        Steps at which ``k`` was capped ((7.46a) not guaranteed there).
    held_steps : int
        Steps at which the caller held the adaptation (``adapt = False``).
    """

    def __init__(self, arm: PlanarArm, home_q_rad: Sequence[float], theta0: Sequence[float],
                 lower: Sequence[float], upper: Sequence[float], adaptation_gain: Sequence[float],
                 k_m1_per_s: Sequence[float], k_p_ns_per_m: Sequence[float], robust_sigma_w: float,
                 robust_gain_max_ns_per_m: float, sign: str = "corrected") -> None:
        if sign not in SIGNS:
            raise ConfigError("sign", sign, f"must be one of {list(SIGNS)}")
        self.arm = arm
        self.home = arm.forward(home_q_rad)
        self.theta = [float(x) for x in theta0]
        self.lower = [float(x) for x in lower]
        self.upper = [float(x) for x in upper]
        self.gain = [float(x) for x in adaptation_gain]
        self.k1 = [float(x) for x in k_m1_per_s]
        self.kp = [float(x) for x in k_p_ns_per_m]
        self.sigma = float(robust_sigma_w)
        self.k_max = float(robust_gain_max_ns_per_m)
        self.sign = -1.0 if sign == "corrected" else 1.0
        self.range_norm = math.sqrt(sum((hi - lo) ** 2 for lo, hi in zip(self.lower, self.upper)))
        self.s = [0.0, 0.0]
        self.robust_gain = 0.0
        self.capped_steps = 0
        self.held_steps = 0

    def joint_state(self, x_m: Sequence[float], xdot_mps: Sequence[float]
                    ) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float, float, float]]:
        """``q``, ``q_dot`` and ``J`` from the measured Cartesian state (inverse kinematics)."""
        q = self.arm.inverse(self.home[0] + x_m[0], self.home[1] + x_m[1])
        j11, j12, j21, j22 = jac = self.arm.jacobian(q)
        det = j11 * j22 - j12 * j21
        qd = ((j22 * xdot_mps[0] - j12 * xdot_mps[1]) / det, (j11 * xdot_mps[1] - j21 * xdot_mps[0]) / det)
        return q, qd, jac

    def regressor(self, q, qd, jac, xr_d: Sequence[float], xr_dd: Sequence[float]):
        """``phi_m^T`` (2 x 4) of (7.27): ``J^-T Y(q, q_dot, q_r_dot, q_r_dd)``."""
        l1, l2 = self.arm.link1_length_m, self.arm.link2_length_m
        j11, j12, j21, j22 = jac
        det = j11 * j22 - j12 * j21
        qr_d = ((j22 * xr_d[0] - j12 * xr_d[1]) / det, (j11 * xr_d[1] - j21 * xr_d[0]) / det)
        # J_dot q_r_dot
        c1, s1 = math.cos(q[0]), math.sin(q[0])
        c12, s12 = math.cos(q[0] + q[1]), math.sin(q[0] + q[1])
        w12 = qd[0] + qd[1]
        jd = (-l1 * c1 * qd[0] - l2 * c12 * w12, -l2 * c12 * w12, -l1 * s1 * qd[0] - l2 * s12 * w12, -l2 * s12 * w12)
        r0 = xr_dd[0] - (jd[0] * qr_d[0] + jd[1] * qr_d[1])
        r1 = xr_dd[1] - (jd[2] * qr_d[0] + jd[3] * qr_d[1])
        qr_dd = ((j22 * r0 - j12 * r1) / det, (j11 * r1 - j21 * r0) / det)
        y1, y2 = self.arm.joint_regressor(q, qd, qr_d, qr_dd)
        # J^-T = [[j22, -j21], [-j12, j11]] / det
        return (tuple((j22 * a - j21 * b) / det for a, b in zip(y1, y2)),
                tuple((-j12 * a + j11 * b) / det for a, b in zip(y1, y2)))

    def step(self, x_m: Sequence[float], xdot_mps: Sequence[float], f_h_n: Sequence[float],
             x_md: Sequence[float], xdot_md: Sequence[float], xddot_md: Sequence[float], dt_s: float,
             adapt: bool = True) -> list[float]:
        """The actuator force ``u_mc`` (N, Cartesian) for this period; updates ``theta_m_hat``.

        ``adapt = False`` holds ``theta_m_hat`` for this period: the caller passes it
        while the device could not apply the last command (force limit, slew
        limit), when ``s_m`` measures the actuator's saturation, not the model's
        error, and adapting on it winds the estimate up to its bounds.

        Parameters
        ----------
        x_m, xdot_mps : sequence of float, shape (2,)
            Measured master position (from home) and velocity.
        f_h_n : sequence of float, shape (2,)
            Measured operator force ``F_hc``.
        x_md, xdot_md, xddot_md : sequence of float, shape (2,)
            Target trajectory (7.40) now.
        dt_s : float

        Returns
        -------
        list of float, shape (2,)
        """
        q, qd, jac = self.joint_state(x_m, xdot_mps)
        k1 = self.k1
        e = (x_m[0] - x_md[0], x_m[1] - x_md[1])
        ed = (xdot_mps[0] - xdot_md[0], xdot_mps[1] - xdot_md[1])
        s = [ed[0] + k1[0] * e[0], ed[1] + k1[1] * e[1]]                                  # (7.42)
        xr_d = (xdot_md[0] - k1[0] * e[0], xdot_md[1] - k1[1] * e[1])
        xr_dd = (xddot_md[0] - k1[0] * ed[0], xddot_md[1] - k1[1] * ed[1])
        (a0, a1, a2, a3), (b0, b1, b2, b3) = self.regressor(q, qd, jac, xr_d, xr_dd)
        th = self.theta
        t0, t1, t2, t3 = th
        norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
        k, capped = robust_gain(norm, self.range_norm, self.sigma, self.k_max)
        self.capped_steps += capped
        s0, s1 = s
        u = [a0 * t0 + a1 * t1 + a2 * t2 + a3 * t3 - f_h_n[0] - (k + self.kp[0]) * s0,
             b0 * t0 + b1 * t1 + b2 * t2 + b3 * t3 - f_h_n[1] - (k + self.kp[1]) * s1]     # (7.44)
        c = self.sign
        g0, g1, g2, g3 = self.gain
        rate = [c * g0 * (a0 * s0 + b0 * s1), c * g1 * (a1 * s0 + b1 * s1), c * g2 * (a2 * s0 + b2 * s1),
                c * g3 * (a3 * s0 + b3 * s1)]                                               # P(-Gamma_m phi_m s_m)
        if adapt:
            self.theta = projected_step(th, project_componentwise(rate, th, self.lower, self.upper), dt_s,
                                        self.lower, self.upper)
        else:
            self.held_steps += 1
        self.s = s
        self.robust_gain = k
        return u


class CartesianMasterARC(MasterARC):
    """The master law (7.42)-(7.46) for a device whose dynamics are not modelled: a
    Phantom Omni or a Novint Falcon on two of its axes.

    Its Cartesian dynamics on the two axes are taken as a mass and a constant
    force per axis (gravity of the moving parts, spring offsets)::

        M_c x_dd + G_c = u_mc + F_hc,   M_c = diag(m_1, m_2),  G_c = [g_1, g_2]

    so property 2 reads ``M_c x_r_dd + G_c = phi_m^T theta_m`` with
    ``theta_m = [m_1, m_2, g_1, g_2]`` (kg, kg, N, N) and::

        phi_m^T = [[x_r_dd,1  0  1  0], [0  x_r_dd,2  0  1]]

    The law, its adaptation, projection and robust term are :class:`MasterARC`'s;
    what the model leaves out (friction, the linkage's configuration-dependent
    inertia, Coriolis terms) is the bounded disturbance the robust term (7.46)
    is there for. No geometry and no inverse kinematics: positions come from the
    device in its own frame (from where it started), so it never has a
    singularity of its own.

    Parameters
    ----------
    theta0, lower, upper : sequence of float, shape (4,)
        ``[m_1, m_2, g_1, g_2]`` initial estimate and box.
    adaptation_gain, k_m1_per_s, k_p_ns_per_m, robust_sigma_w, robust_gain_max_ns_per_m, sign
        As :class:`MasterARC`.
    """

    def __init__(self, theta0: Sequence[float], lower: Sequence[float], upper: Sequence[float],
                 adaptation_gain: Sequence[float], k_m1_per_s: Sequence[float], k_p_ns_per_m: Sequence[float],
                 robust_sigma_w: float, robust_gain_max_ns_per_m: float, sign: str = "corrected") -> None:
        super().__init__(PlanarArm(), (0.0, math.pi / 2), theta0, lower, upper, adaptation_gain, k_m1_per_s,
                         k_p_ns_per_m, robust_sigma_w, robust_gain_max_ns_per_m, sign)
        self.arm = None
        self.home = (0.0, 0.0)

    def joint_state(self, x_m, xdot_mps):
        """No joint space: the model is Cartesian."""
        return None, None, None

    def regressor(self, q, qd, jac, xr_d, xr_dd):
        """``phi_m^T`` (2 x 4) of the Cartesian model (see the class notes)."""
        return (xr_dd[0], 0.0, 1.0, 0.0), (0.0, xr_dd[1], 0.0, 1.0)
