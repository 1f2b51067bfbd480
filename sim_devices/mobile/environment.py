"""Environment models acting on the carried object: free space, or a
spring-damper wall (a half-space) that the object can press against.

An environment is any object with ``wrench(pose, twist) -> (4,)`` returning
``[f_x, f_y, f_z, m_z]`` (N, N m) applied at the object's centre, world frame.
Chapter 7's remote environment ``f_e = K_e x + B_e x_dot`` is the wall below
with the contact sitting on the object's centre.
"""

from __future__ import annotations


import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import check_array, check_number

__all__ = ["FreeSpace", "WallContact"]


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
