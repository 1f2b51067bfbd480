"""Gradient parameter adaptation with box projection.

The adaptive laws of chapters 5 and 6 -- ``p_hat_dot = -Gamma^{-1} Y^T eta_e``
(5.38) and ``Theta_hat_dot = -Gamma^{-1} Y^T e_x`` (6.22) -- are pure gradient
laws. They keep the estimates bounded only through the Lyapunov argument, which
breaks as soon as the model is imperfect (discretisation, unmodelled grasp
forces). :func:`projected_gradient_step` adds the usual box projection: after
the Euler step every estimate is clipped to ``[lower, upper]``. Inside the box
the law is exactly the thesis' one; at the box faces the component that would
leave it is dropped, which does not increase ``theta_tilde^T Gamma theta_tilde``
when the true parameters are inside the box (Gamma diagonal).

Pure math: explicit ``dt``, no clocks.
"""

from __future__ import annotations

import numpy as np


def projected_gradient_step(theta_hat, regressor, error, gamma_inv, dt_s: float, lower, upper) -> np.ndarray:
    """One Euler step of ``theta_hat_dot = -Gamma^{-1} Y^T e`` with box projection.

    Parameters
    ----------
    theta_hat : ndarray, shape (p,)
        Current estimate.
    regressor : ndarray, shape (m, p)
        ``Y`` (N m / parameter unit).
    error : ndarray, shape (m,)
        The sliding / velocity error (``eta_e`` in (5.38), ``e_x`` in (6.22)).
    gamma_inv : float or ndarray, shape (p,) or (p, p)
        ``Gamma^{-1}``.
    dt_s : float
        Step (s).
    lower, upper : ndarray, shape (p,)
        Box bounds (``lower <= upper``; ``-inf``/``inf`` allowed).

    Returns
    -------
    ndarray, shape (p,)
        The new estimate, inside the box.
    """
    grad = regressor.T @ error
    if isinstance(gamma_inv, np.ndarray) and gamma_inv.ndim == 2:
        step = gamma_inv @ grad
    else:
        step = gamma_inv * grad
    # np.minimum/np.maximum: same result as np.clip, a third of its call overhead
    return np.minimum(np.maximum(theta_hat - dt_s * step, lower), upper)


def parameter_box(nominal, *, rel: float = 3.0, abs_min: float = 0.5):
    """A symmetric box around ``nominal``: ``nominal +- max(rel |nominal|, abs_min)``.

    Parameters
    ----------
    nominal : ndarray, shape (p,)
    rel : float
        Relative half width.
    abs_min : float
        Smallest half width (for parameters whose nominal value is 0).

    Returns
    -------
    (lower, upper) : tuple of ndarray, shape (p,)
    """
    nominal = np.asarray(nominal, dtype=float)
    half = np.maximum(rel * np.abs(nominal), abs_min)
    return nominal - half, nominal + half
