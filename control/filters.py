"""Signal filters for the control loops (pure math, explicit ``dt``).

The thesis' experiments (section 3.3.2) obtain velocities by differentiating
positions and passing them through a single-pole filter (printed as
``1/(s+3)``; as tdpc.md says, the cutoff is treated as a setting and the filter
is normalised to unit DC gain, ``w_c / (s + w_c)``).
"""

from __future__ import annotations

import math

import numpy as np

from hapbridge.errors import ConfigError


def low_pass_coefficient(cutoff_rad_per_s: float, dt: float) -> float:
    """Exact (zero-order-hold) discretisation of ``w_c / (s + w_c)``.

    Parameters
    ----------
    cutoff_rad_per_s : float
        ``w_c`` (rad/s), > 0.
    dt : float
        Sample period (s), > 0.

    Returns
    -------
    float
        ``a = 1 - exp(-w_c dt)`` for ``y[k+1] = y[k] + a (u[k] - y[k])``.
    """
    return 1.0 - math.exp(-cutoff_rad_per_s * dt)


def filtered_rate(x: np.ndarray, x_prev: np.ndarray | None, rate_prev: np.ndarray | None,
                  dt_s: float, tau_s: float) -> np.ndarray:
    """Rate of a reference signal: backward difference through a first-order
    low-pass of time constant ``tau_s`` (forward-Euler form)::

        r[k] = r[k-1] + a ((x[k] - x[k-1]) / dt - r[k-1]),   a = dt / (tau + dt)

    Parameters
    ----------
    x, x_prev : ndarray, same shape
        This and the previous sample; ``x_prev = None`` on the first call gives zeros.
    rate_prev : ndarray or None
        ``r[k-1]``.
    dt_s, tau_s : float
        Sample period (s, > 0) and filter time constant (s); ``tau_s <= 0``
        returns the unfiltered difference.
    """
    if x_prev is None:
        return np.zeros_like(x)
    raw = (x - x_prev) / dt_s
    if tau_s <= 0 or rate_prev is None:
        return raw
    return rate_prev + (dt_s / (tau_s + dt_s)) * (raw - rate_prev)


class DifferentiatingLowPass:
    """Velocity from positions: backward difference, then ``w_c / (s + w_c)``.

    ``v_raw[k] = (x[k] - x[k-1]) / dt``; ``v[k] = v[k-1] + a (v_raw[k] - v[k-1])``
    with ``a`` from :func:`low_pass_coefficient`. The first sample gives 0.

    Parameters
    ----------
    cutoff_rad_per_s : float
    dt : float
    """

    __slots__ = ("a", "dt", "x_prev", "v")

    def __init__(self, cutoff_rad_per_s: float, dt: float) -> None:
        if not (math.isfinite(cutoff_rad_per_s) and cutoff_rad_per_s > 0):
            raise ConfigError("velocity_filter_rad_per_s", cutoff_rad_per_s, "must be a finite number > 0")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError("dt", dt, "must be a finite number > 0")
        self.a = low_pass_coefficient(cutoff_rad_per_s, dt)
        self.dt = dt
        self.x_prev: float | None = None
        self.v = 0.0

    def reset(self) -> None:
        self.x_prev = None
        self.v = 0.0

    def step(self, x: float) -> float:
        """Feed position ``x`` (m); return the filtered velocity (m/s)."""
        if self.x_prev is not None:
            self.v += self.a * ((x - self.x_prev) / self.dt - self.v)
        self.x_prev = x
        return self.v
