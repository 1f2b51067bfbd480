"""The robust terms ``u_f`` (7.46) and ``u_r`` (7.55) of the adaptive robust laws.

Both laws leave the closed loop ``M s_dot + C s = -K s + u + phi^T theta_tilde``
(7.45), (7.54) and ask for a ``u`` with

    (a) s^T (u + phi^T theta_tilde) <= sigma,     (b) s^T u <= 0.

The standard choice is the damping ``u = -k s`` with ``k = h^2 / (4 sigma)``
and ``h >= ||phi|| ||theta_max - theta_min||`` (docs/arc.md): then
``s^T phi^T theta_tilde <= |s| h`` for every ``theta`` in the box and
``-k |s|^2 + h |s| <= h^2 / (4 k) = sigma``, so (a) holds; (b) holds for any
``k >= 0``.

``k`` grows with the regressor squared and a 1 kHz loop cannot apply an
arbitrary damping (``k dt / m > 1`` is a discrete instability), so the gain is
capped at ``gain_max``; a capped step no longer guarantees (a), and the laws
count those steps (docs/arc.md).
"""

from __future__ import annotations

import math

__all__ = ["robust_gain"]


def robust_gain(regressor_norm: float, theta_range_norm: float, sigma_w: float,
                gain_max_ns_per_m: float) -> tuple[float, bool]:
    """The damping ``k`` of ``u = -k s`` that satisfies (7.46)/(7.55), capped.

    Parameters
    ----------
    regressor_norm : float
        An upper bound on the operator norm of the regressor ``phi^T``
        (N per parameter unit); the Frobenius norm is one.
    theta_range_norm : float
        ``||theta_max - theta_min||`` (parameter units).
    sigma_w : float
        ``sigma`` (W = N m/s), > 0.
    gain_max_ns_per_m : float
        Cap on ``k`` (N s/m).

    Returns
    -------
    gain_ns_per_m : float
        ``min(h^2 / (4 sigma), gain_max)`` with ``h = regressor_norm * theta_range_norm``.
    capped : bool
        True when the cap was active (condition (a) is then not guaranteed).
    """
    h = regressor_norm * theta_range_norm
    k = h * h / (4.0 * sigma_w)
    if not math.isfinite(k) or k > gain_max_ns_per_m:
        return float(gain_max_ns_per_m), True
    return k, False
