"""Signal filters for the control loops (pure math, explicit ``dt``).

The thesis' experiments (section 3.3.2) obtain velocities by differentiating
positions and passing them through a single-pole filter (printed as
``1/(s+3)``; as docs/tdpc.md says, the cutoff is treated as a setting and the filter
is normalised to unit DC gain, ``w_c / (s + w_c)``).
"""

from __future__ import annotations

import math

import numpy as np

from hapbridge.validate import check_number


def low_pass_coefficient(cutoff_rad_per_s: float, dt_s: float) -> float:
    """Gain of the first-order low-pass ``w_c / (s + w_c)`` discretised exactly
    for an input held over each step (zero-order hold).

    The filter is ``y[k+1] = y[k] + a (u[k] - y[k])`` with ``a = 1 - exp(-w_c dt)``:
    its step response at the samples is the continuous ``1 - exp(-w_c t_k)``
    for any step, where the forward-Euler gain ``w_c dt / (1 + w_c dt)`` is only
    its first-order approximation. This is the one low-pass coefficient of the
    package: the control filters, the reference-rate filters of chapters 5/6,
    the Falcon velocity estimate and the force-sensor channels all use it.

    Parameters
    ----------
    cutoff_rad_per_s : float
        ``w_c`` (rad/s), >= 0 (a cutoff in Hz is ``2 pi f_c``).
    dt_s : float
        Step (s), >= 0.

    Returns
    -------
    float
        ``a`` in ``[0, 1)``; 0 for a zero cutoff or a zero step (the output holds).
    """
    return 1.0 - math.exp(-cutoff_rad_per_s * dt_s)


def low_pass_coefficient_tau(tau_s: float, dt_s: float) -> float:
    """:func:`low_pass_coefficient` for a time constant: ``w_c = 1 / tau_s``.

    Parameters
    ----------
    tau_s : float
        Time constant (s), > 0.
    dt_s : float
        Step (s), >= 0.
    """
    return low_pass_coefficient(1.0 / tau_s, dt_s)


def filtered_rate(x: np.ndarray, x_prev: np.ndarray | None, rate_prev: np.ndarray | None,
                  dt_s: float, tau_s: float) -> np.ndarray:
    """Rate of a reference signal: backward difference through a first-order
    low-pass of time constant ``tau_s``::

        r[k] = r[k-1] + a ((x[k] - x[k-1]) / dt - r[k-1]),   a = 1 - exp(-dt / tau)

    (:func:`low_pass_coefficient_tau`).

    Parameters
    ----------
    x, x_prev : ndarray, same shape
        This and the previous sample; ``x_prev = None`` on the first call gives zeros.
    rate_prev : ndarray or None
        ``r[k-1]``; ``None`` (the second call) gives the unfiltered difference.
    dt_s, tau_s : float
        Sample period (s, > 0) and filter time constant (s); ``tau_s <= 0``
        returns the unfiltered difference.
    """
    if x_prev is None:
        return np.zeros_like(x)
    raw = (x - x_prev) / dt_s
    if tau_s <= 0 or rate_prev is None:
        return raw
    return rate_prev + low_pass_coefficient_tau(tau_s, dt_s) * (raw - rate_prev)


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
        check_number("velocity_filter_rad_per_s", cutoff_rad_per_s, positive=True)
        check_number("dt", dt, positive=True)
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


class CriticalLowPass2:
    """``1 / (tau s + 1)^2`` on ``n`` channels, exact zero-order-hold discretisation.

    The chapter-7 filters ``H_f`` (7.33) and ``H_r`` (7.51) are this filter.
    State per channel: output ``y`` and its rate ``v``; with the input ``u``
    held over a step of ``dt``::

        [y', v'] = Phi [y, v] + g u,
        Phi = exp(-h) [[1 + h, dt], [-h / tau, 1 - h]],   h = dt / tau,
        g   = [1 - (1 + h) exp(-h), (h / tau) exp(-h)]

    (the exact step response of the filter over one period). Because the map
    is exact for a held input, filtering both sides of a linear relation
    ``F[k] = phi[k]^T theta`` keeps ``F_f = phi_f^T theta`` exactly (7.33),
    provided both filters start from consistent states (:meth:`reset`).

    Parameters
    ----------
    tau_s : float
        Time constant (s), > 0.
    dt_s : float
        Step (s), > 0.
    n : int
        Channels.
    """

    __slots__ = ("tau_s", "dt_s", "n", "p11", "p12", "p21", "p22", "g1", "g2", "y", "v", "ready")

    def __init__(self, tau_s: float, dt_s: float, n: int) -> None:
        check_number("filter_time_constant_s", tau_s, positive=True)
        check_number("dt_s", dt_s, positive=True)
        self.tau_s, self.dt_s, self.n = float(tau_s), float(dt_s), int(n)
        h = dt_s / tau_s
        e = math.exp(-h)
        self.p11, self.p12 = e * (1.0 + h), e * dt_s
        self.p21, self.p22 = -e * h / tau_s, e * (1.0 - h)
        self.g1, self.g2 = 1.0 - (1.0 + h) * e, (h / tau_s) * e
        self.y = [0.0] * self.n
        self.v = [0.0] * self.n
        self.ready = False

    def reset(self, u) -> None:
        """Start at rest on the input ``u`` (n floats): ``y = u``, ``v = 0`` (steady state)."""
        self.y = [float(x) for x in u]
        self.v = [0.0] * self.n
        self.ready = True

    def step(self, u) -> tuple[list[float], list[float], list[float]]:
        """Advance one step with ``u`` (n floats) held over it.

        The first call starts the filter at rest on ``u`` (:meth:`reset`).

        Returns
        -------
        y, v : list of float, shape (n,)
            Output and its rate at the **start** of the step (the state the
            input ``u`` has not yet moved).
        a_mean : list of float, shape (n,)
            Mean second derivative over the step, ``(v' - v) / dt``: what a
            zero-order-hold command should produce over the period (see
            :meth:`instantaneous_acceleration` for the sampled value).
        """
        if not self.ready:
            self.reset(u)
        p11, p12, p21, p22, g1, g2 = self.p11, self.p12, self.p21, self.p22, self.g1, self.g2
        inv_dt = 1.0 / self.dt_s
        y0, v0 = self.y, self.v
        y1, v1, a = [], [], []
        for y, v, x in zip(y0, v0, u):
            vn = p21 * y + p22 * v + g2 * x
            y1.append(p11 * y + p12 * v + g1 * x)
            v1.append(vn)
            a.append((vn - v) * inv_dt)
        self.y, self.v = y1, v1
        return y0, v0, a

    def instantaneous_acceleration(self, u) -> list[float]:
        """``y_dd = (u - y) / tau^2 - 2 v / tau`` at the current state (n floats):
        the filter's second derivative at the sampling instant, which jumps
        with every step of a held input (the sampled-``H_r`` bias, docs/arc.md).
        Call it before :meth:`step` of the same input."""
        if not self.ready:
            self.reset(u)
        tau = self.tau_s
        return [(x - y) / (tau * tau) - 2.0 * v / tau for y, v, x in zip(self.y, self.v, u)]
