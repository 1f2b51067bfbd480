"""Environment models acting on the carried object: free space, or a
spring-damper wall (a half-space) that the object can press against.

An environment is any object with ``wrench(pose, twist) -> (4,)`` returning
``[f_x, f_y, f_z, m_z]`` (N, N m) applied at the object's centre, world frame.
Chapter 7's remote environment ``f_e = K_e x + B_e x_dot`` is the wall below
with the contact sitting on the object's centre.
"""

from __future__ import annotations

import math

import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import check_array, check_number

__all__ = ["FreeSpace", "LinearContact", "WallContact"]


class FreeSpace:
    """No contact: the environment exerts no wrench."""

    def wrench(self, pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """Zero wrench (4,)."""
        return np.zeros(4)


class WallContact:
    """A flat wall: unilateral spring-damper contact with the object's centre.

    The free side is ``n . p <= offset_m``; with penetration
    ``d = n . p - offset_m > 0`` the wall pushes along ``-n`` with
    ``f_n = max(0, k d + b (n . p_dot))`` (it never pulls, so the damping
    cannot glue the object to the wall).

    Parameters
    ----------
    normal : array_like, shape (3,)
        Outward normal of the wall surface, pointing into the wall (normalised here).
    offset_m : float
        Wall position along ``normal`` (m).
    stiffness_npm : float
        ``k`` (N/m, >= 0).
    damping_nspm : float
        ``b`` (N s/m, >= 0).
    """

    def __init__(self, normal: np.ndarray, offset_m: float, stiffness_npm: float, damping_nspm: float = 0.0) -> None:
        n = check_array("wall.normal", normal, (3,))
        if np.linalg.norm(n) < 1e-12:
            raise ConfigError("wall.normal", n.tolist(), "must be a non-zero 3-vector")
        check_number("wall.offset_m", offset_m)
        check_number("wall.stiffness_npm", stiffness_npm, nonneg=True)
        check_number("wall.damping_nspm", damping_nspm, nonneg=True)
        self.normal = n / np.linalg.norm(n)
        self.offset_m = float(offset_m)
        self.stiffness_npm = float(stiffness_npm)
        self.damping_nspm = float(damping_nspm)

    def penetration_m(self, pose: np.ndarray) -> float:
        """``n . p - offset`` (m); positive inside the wall."""
        return float(self.normal @ pose[:3]) - self.offset_m

    def wrench(self, pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """Contact wrench (4,) ``[f, m_z = 0]`` on the object."""
        d = self.penetration_m(pose)
        out = np.zeros(4)
        if d > 0.0:
            fn = self.stiffness_npm * d + self.damping_nspm * float(self.normal @ twist[:3])
            if fn > 0.0:
                out[:3] = -fn * self.normal
        return out

    def potential_energy_j(self, pose: np.ndarray) -> float:
        """Energy stored in the spring, ``k d^2 / 2`` for ``d > 0`` (J)."""
        d = self.penetration_m(pose)
        return 0.5 * self.stiffness_npm * d * d if d > 0.0 else 0.0


class LinearContact:
    """Chapter 7's remote environment (7.4): a bilateral linear contact on two world
    axes of the object's centre,

        F_e = B_e x_dot + K_e (x - x_rest) + C_e     (per axis),

    which the object feels as ``-F_e`` (7.3). ``B_e`` may be negative (section
    7.3 has ``B_e2 = -30`` N s/m: an active environment that feeds energy in).

    Parameters
    ----------
    axes : sequence of int, length 2
        World axes (0 = x, 1 = y, 2 = z) of the contact.
    rest_m : array_like, shape (3,)
        Object position at which the contact exerts ``C_e`` only.
    damping_ns_per_m, stiffness_n_per_m, offset_n : sequence of float, length 2
        ``B_e``, ``K_e``, ``C_e``.
    """

    def __init__(self, axes, rest_m, damping_ns_per_m, stiffness_n_per_m, offset_n=(0.0, 0.0)) -> None:
        axes = [int(a) for a in axes]
        if len(axes) != 2 or len(set(axes)) != 2 or any(a not in (0, 1, 2) for a in axes):
            raise ConfigError("environment.axes", axes, "must be two distinct world axes in 0..2")
        for key, v in (("damping_ns_per_m", damping_ns_per_m), ("stiffness_n_per_m", stiffness_n_per_m),
                       ("offset_n", offset_n)):
            if len(v) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                      for x in v):
                raise ConfigError(f"environment.{key}", list(v), "must be 2 finite numbers (one per task axis)")
        rest = np.asarray(rest_m, dtype=float).reshape(-1)
        if rest.shape != (3,) or not np.all(np.isfinite(rest)):
            raise ConfigError("environment.rest_m", rest_m, "must be 3 finite numbers")
        self.axes = axes
        self.rest = [float(rest[a]) for a in axes]
        self.b = [float(x) for x in damping_ns_per_m]
        self.k = [float(x) for x in stiffness_n_per_m]
        self.c = [float(x) for x in offset_n]

    def contact_force(self, pose: np.ndarray, twist: np.ndarray) -> list[float]:
        """``F_e`` on the two axes (N): what a force sensor between object and environment reads."""
        # one conversion to Python floats instead of one numpy scalar per entry (1 kHz path)
        p = pose.tolist() if isinstance(pose, np.ndarray) else [float(x) for x in pose]
        v = twist.tolist() if isinstance(twist, np.ndarray) else [float(x) for x in twist]
        return [self.b[i] * v[a] + self.k[i] * (p[a] - self.rest[i]) + self.c[i] for i, a in enumerate(self.axes)]

    def wrench(self, pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """``-F_e`` on the object, as a wrench ``[f_x, f_y, f_z, m_z]`` (4,)."""
        out = [0.0, 0.0, 0.0, 0.0]
        for a, f in zip(self.axes, self.contact_force(pose, twist)):
            out[a] = -f
        return np.array(out)

    def potential_energy_j(self, pose: np.ndarray) -> float:
        """``K_e d^2 / 2`` summed over the axes (J), ``d`` from the rest point."""
        return sum(0.5 * k * (float(pose[a]) - r) ** 2 for k, a, r in zip(self.k, self.axes, self.rest))
