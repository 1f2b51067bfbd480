"""Distribution of the object wrench to the slaves, (7.60)-(7.61).

The object law (7.53) gives one wrench ``u_S`` for the object; the slaves
share it through ``u_S = A_s [u_s1; ...; u_sn]`` (``A_s = [A_1^-T ... A_n^-T]``
in the thesis). Here each slave's input is the force its end-effector exerts
on the object (world frame, 3 per slave; the arm turns it into torques with
``J_i^T``), so ``A_s`` is the grasp matrix ``G`` of
:func:`hapbridge.control.cooperative.grasp_matrix` (4 x 3N, wrench rows
``[f_x, f_y, f_z, m_z]``).

(7.60) with the weighted pseudo-inverse, including the inverse the printed
formula omits (docs/arc.md)::

    [u_s1 .. u_sn] = A_s^+ u_S + F_int,   A_s^+ = Q^-1 A_s^T (A_s Q^-1 A_s^T)^-1,   A_s F_int = 0

``A_s^+ u`` is the input of least ``u^T Q u`` that produces ``u`` (a right
inverse: ``A_s A_s^+ = I``); ``F_int`` is any internal force, e.g.
``(I - A_s^+ A_s) h`` for a desired squeeze ``h`` (:func:`internal_force`).
The printed alternative (7.61), ``F_int = [A_1^T, -A_2^T, A_3^T, ...] f_d``,
cancels in ``A_s F_int`` only for an even number of identical-map slaves
(:func:`alternating_internal_force`; tested, docs/arc.md); section 7.3 uses
``f_d = 0`` anyway.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["slave_weights", "weighted_pseudo_inverse", "internal_force", "squeeze_forces",
           "alternating_internal_force"]


def slave_weights(weights: Sequence[float], dim: int = 3) -> np.ndarray:
    """``diag(Q)`` (N dim,) from one weight per slave: ``Q = diag(q_i) (x) I_dim``."""
    return np.repeat(np.asarray(weights, dtype=float), dim)


def weighted_pseudo_inverse(a: np.ndarray, q_diag: np.ndarray) -> np.ndarray:
    """``A^+ = Q^-1 A^T (A Q^-1 A^T)^-1`` (7.60), shape (n, m).

    Parameters
    ----------
    a : ndarray, shape (m, n)
        ``A_s``, full row rank (a grasp whose matrix has rank 4, see
        :func:`hapbridge.control.cooperative.check_grasp`).
    q_diag : ndarray, shape (n,)
        ``diag(Q)`` > 0.

    Returns
    -------
    ndarray, shape (n, m)
        ``A A^+ = I_m``; ``A^+ u`` minimises ``x^T Q x`` subject to ``A x = u``.
    """
    qa = a.T / q_diag[:, None]                       # Q^-1 A^T
    return qa @ np.linalg.inv(a @ qa)


def internal_force(a: np.ndarray, a_pinv: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``F_int = (I - A^+ A) h`` (n,): the part of ``h`` that does not move the object (``A F_int = 0``)."""
    return h - a_pinv @ (a @ h)


def squeeze_forces(grasp_arms_m: np.ndarray, squeeze_n: float) -> np.ndarray:
    """Each grasp pushing towards the object centre with ``squeeze_n`` (horizontal), shape (3N,).

    Parameters
    ----------
    grasp_arms_m : ndarray, shape (N, 3)
        Grasp points relative to the object centre (world frame).
    squeeze_n : float
        Inward force per grasp (N); ``f_d = 0`` in section 7.3.
    """
    r = np.asarray(grasp_arms_m, dtype=float).copy()
    r[:, 2] = 0.0
    norm = np.linalg.norm(r, axis=1)
    out = np.zeros_like(r)
    ok = norm > 1e-12
    out[ok] = -squeeze_n * r[ok] / norm[ok, None]
    return out.reshape(-1)


def alternating_internal_force(a_blocks: Sequence[np.ndarray], f_d: np.ndarray) -> np.ndarray:
    """The printed (7.61), ``F_int = [A_1^T; -A_2^T; A_3^T; ...] f_d`` (alternating signs).

    Parameters
    ----------
    a_blocks : sequence of ndarray, shape (k, k) each
        The slaves' square object maps ``A_i`` (the thesis' kinematic chain).
    f_d : ndarray, shape (k,)

    Returns
    -------
    ndarray, shape (N k,)
    """
    return np.concatenate([(1.0 if i % 2 == 0 else -1.0) * (np.asarray(a).T @ f_d) for i, a in enumerate(a_blocks)])
