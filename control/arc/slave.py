"""Slave side of the chapter-7 scheme: the object reference ``H_r``, the adaptive robust
object law (7.51)-(7.55) and the object's pose from the grasps.

Object task space (section 7.3, docs/arc.md): two world axes of the object's
centre, ``x_o = [p_o[a0], p_o[a1]] - rest`` (by default world ``x`` and ``z``:
the master's vertical plane), measured from the environment's rest point.
The combined dynamics of object and slaves (7.26) on those axes,
``M_S x_o_dd + C_S x_o_d + G_S = u_S - F_e``, are parameterised by property 2
(7.28) with the lumped diagonal inertia and constant gravity terms::

    theta_o = [m_S1, m_S2, g_S1, g_S2]  (kg, kg, N, N),
    phi_o^T = [[x_r1_dd, 0, 1, 0], [0, x_r2_dd, 0, 1]]

(``C_o = 0``; the slaves' reflected Coriolis terms, the off-diagonal reflected
inertia and its configuration dependence are left to the robust term --
docs/arc.md says why that is enough here).

Pure math on Python floats: no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from hapbridge.control.arc.projection import project_componentwise, projected_step
from hapbridge.control.arc.robust import robust_gain
from hapbridge.control.filters import CriticalLowPass2
from hapbridge.errors import ConfigError

__all__ = ["ObjectReference", "ObjectARC", "ObjectFromGrasps", "object_state_from_grasps", "ACCELERATION_FEEDFORWARD"]

ACCELERATION_FEEDFORWARD = ("step-mean", "sampled")


class ObjectReference:
    """``x_od = H_r[k_m Phi_o(x_m(t - T))]`` with its first two derivatives (7.51), ``H_r = 1/(tau_r s + 1)^2``.

    The received master position is held between samples (a real link
    delivers samples); ``H_r`` is discretised exactly for a held input
    (:class:`~hapbridge.control.filters.CriticalLowPass2`). The acceleration
    fed forward is, by default, the **mean** of ``x_od_dd`` over the coming
    step (``"step-mean"``); ``"sampled"`` gives the instantaneous value at the
    sample, which right after each input step jumps by ``dr / tau_r^2`` and
    biases the feed-forward (docs/arc.md, pitfall "sampled H_r").

    Parameters
    ----------
    tau_s : float
        ``tau_r`` (s).
    dt_s : float
    k_m : float
        Position scale master -> object (``Phi_o`` = identity on the 2-D task space).
    acceleration : str
        ``"step-mean"`` or ``"sampled"``.
    """

    def __init__(self, tau_s: float, dt_s: float, k_m: float, acceleration: str = "step-mean") -> None:
        if acceleration not in ACCELERATION_FEEDFORWARD:
            raise ConfigError("acceleration_feedforward", acceleration, f"must be one of {list(ACCELERATION_FEEDFORWARD)}")
        self.filter = CriticalLowPass2(tau_s, dt_s, 2)
        self.k_m = float(k_m)
        self.sampled = acceleration == "sampled"

    def step(self, x_master_m: Sequence[float]) -> tuple[list[float], list[float], list[float]]:
        """``(x_od, x_od_dot, x_od_dd)`` now (m, m/s, m/s^2), from the newest received master position."""
        u = (self.k_m * x_master_m[0], self.k_m * x_master_m[1])
        if self.sampled:
            acc = self.filter.instantaneous_acceleration(u)
            y, v, _ = self.filter.step(u)
            return y, v, acc
        return self.filter.step(u)


class ObjectARC:
    """Adaptive robust control of the object held by the slaves, (7.51)-(7.55).

    ::

        e_s = x_o - x_od,  s_s = e_s_dot + k_s1 e_s,  x_r_d = x_od_d - k_s1 e_s,  x_r_dd = x_od_dd - k_s1 e_s_dot
        u_S = -K_d s_s + u_r + phi_o^T theta_o_hat + F_e                 (7.53)
        theta_o_hat_dot = P(-Gamma_o phi_o s_s)                           (7.53)
        u_r = -k s_s,  k = min(h^2 / (4 sigma_s), k_max),  h = ||phi_o|| ||theta_max - theta_min||   (7.55)

    Parameters
    ----------
    k_s1_per_s, k_d_ns_per_m : sequence of float, shape (2,)
        ``diag(k_s1)`` (1/s), ``diag(K_d)`` (N s/m).
    theta0, lower, upper : sequence of float, shape (4,)
        ``[m_S1, m_S2, g_S1, g_S2]`` initial estimate and box (kg, kg, N, N).
    adaptation_gain : sequence of float, shape (4,)
        ``diag(Gamma_o)`` (not given by the thesis).
    robust_sigma_w, robust_gain_max_ns_per_m : float
        ``sigma_s`` (W) and the cap on ``k`` (N s/m).

    Attributes
    ----------
    theta : list of float, shape (4,)
    s : list of float, shape (2,)
    capped_steps : int
    """

    def __init__(self, k_s1_per_s: Sequence[float], k_d_ns_per_m: Sequence[float], theta0: Sequence[float],
                 lower: Sequence[float], upper: Sequence[float], adaptation_gain: Sequence[float],
                 robust_sigma_w: float, robust_gain_max_ns_per_m: float) -> None:
        self.k1 = [float(x) for x in k_s1_per_s]
        self.kd = [float(x) for x in k_d_ns_per_m]
        self.theta = [float(x) for x in theta0]
        self.lower = [float(x) for x in lower]
        self.upper = [float(x) for x in upper]
        self.gain = [float(x) for x in adaptation_gain]
        self.sigma = float(robust_sigma_w)
        self.k_max = float(robust_gain_max_ns_per_m)
        self.range_norm = math.sqrt(sum((hi - lo) ** 2 for lo, hi in zip(self.lower, self.upper)))
        self.s = [0.0, 0.0]
        self.robust_gain = 0.0
        self.capped_steps = 0

    def step(self, x_o: Sequence[float], xdot_o: Sequence[float], x_od: Sequence[float], xdot_od: Sequence[float],
             xddot_od: Sequence[float], f_e_n: Sequence[float], dt_s: float) -> list[float]:
        """The object wrench ``u_S`` (N, task axes) of this period; updates ``theta_o_hat``.

        Parameters
        ----------
        x_o, xdot_o : sequence of float, shape (2,)
            Object position (from the rest point) and velocity.
        x_od, xdot_od, xddot_od : sequence of float, shape (2,)
            Desired object trajectory (:class:`ObjectReference`).
        f_e_n : sequence of float, shape (2,)
            Measured environment force ``F_e`` (assumption 5).
        dt_s : float
        """
        k1 = self.k1
        e = (x_o[0] - x_od[0], x_o[1] - x_od[1])
        ed = (xdot_o[0] - xdot_od[0], xdot_o[1] - xdot_od[1])
        s = [ed[0] + k1[0] * e[0], ed[1] + k1[1] * e[1]]                                   # (7.51)
        a1, a2 = xddot_od[0] - k1[0] * ed[0], xddot_od[1] - k1[1] * ed[1]                  # x_r_dd
        m1, m2, g1, g2 = th = self.theta
        k, capped = robust_gain(math.sqrt(a1 * a1 + a2 * a2 + 2.0), self.range_norm, self.sigma, self.k_max)
        self.capped_steps += capped
        u = [-(self.kd[0] + k) * s[0] + m1 * a1 + g1 + f_e_n[0],
             -(self.kd[1] + k) * s[1] + m2 * a2 + g2 + f_e_n[1]]                            # (7.53)
        g = self.gain
        rate = [-g[0] * a1 * s[0], -g[1] * a2 * s[1], -g[2] * s[0], -g[3] * s[1]]       # -Gamma_o phi_o s_s
        self.theta = projected_step(th, project_componentwise(rate, th, self.lower, self.upper), dt_s,
                                    self.lower, self.upper)
        self.s = s
        self.robust_gain = k
        return u


class ObjectFromGrasps:
    """The object's pose ``[x, y, z, psi]`` and its rate from the end-effectors of a rigid grasp.

    The kinematic chain (7.5)/(7.6) for point grasps ``p_EE_i = p_o + R_z(psi) r_i``:
    ``psi`` from the planar Procrustes fit of the grasp points to the
    end-effectors about their centroids, ``p_o = mean(p_EE) - R_z(psi) mean(r)``;
    the rates by the same fit on the velocities. Exact for a rigid grasp. The
    grasp geometry is fixed, so its centroid and spread are computed once.

    Parameters
    ----------
    grasp_points_m : (N, 3) array_like
        Grasp points in the object frame (N >= 2, not all on one vertical).
    """

    def __init__(self, grasp_points_m) -> None:
        pts = [[float(v) for v in r] for r in grasp_points_m]
        n = len(pts)
        self.n = n
        self.rc = [sum(r[k] for r in pts) / n for k in range(3)]
        self.arms = [(r[0] - self.rc[0], r[1] - self.rc[1]) for r in pts]       # planar arms about the centroid
        self.spread = sum(x * x + y * y for x, y in self.arms)
        if not self.spread > 0.0:
            raise ValueError("grasp points on one vertical: the object's yaw is not observable")

    def __call__(self, ee_pos_m, ee_vel_mps) -> tuple[list[float], list[float]]:
        """``(pose, twist)`` (4 floats each) from end-effector positions and velocities ((N, 3) nested floats)."""
        n = self.n
        pcx = pcy = pcz = vcx = vcy = vcz = 0.0
        for (px, py, pz), (vx, vy, vz) in zip(ee_pos_m, ee_vel_mps):
            pcx += px
            pcy += py
            pcz += pz
            vcx += vx
            vcy += vy
            vcz += vz
        pcx, pcy, pcz, vcx, vcy, vcz = pcx / n, pcy / n, pcz / n, vcx / n, vcy / n, vcz / n
        sc = cc = 0.0
        for (rx, ry), (px, py, _) in zip(self.arms, ee_pos_m):
            dx, dy = px - pcx, py - pcy
            cc += rx * dx + ry * dy
            sc += rx * dy - ry * dx
        psi = math.atan2(sc, cc)
        c, s = math.cos(psi), math.sin(psi)
        num = 0.0
        for (rx, ry), (vx, vy, _) in zip(self.arms, ee_vel_mps):
            num += (c * rx - s * ry) * (vy - vcy) - (s * rx + c * ry) * (vx - vcx)   # (R r) x (v - v_c)
        psid = num / self.spread
        rc = self.rc
        rcx, rcy = c * rc[0] - s * rc[1], s * rc[0] + c * rc[1]
        return ([pcx - rcx, pcy - rcy, pcz - rc[2], psi], [vcx + psid * rcy, vcy - psid * rcx, vcz, psid])


def object_state_from_grasps(ee_pos_m, ee_vel_mps, grasp_points_m) -> tuple[list[float], list[float]]:
    """:class:`ObjectFromGrasps` for a one-off evaluation (builds the geometry each call)."""
    return ObjectFromGrasps(grasp_points_m)(ee_pos_m, ee_vel_mps)
