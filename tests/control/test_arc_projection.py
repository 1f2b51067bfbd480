"""Projection-type adaptation (7.30)-(7.32): property (7.32), feasibility, optimality and the box invariant."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control.arc.projection import clip_to_box, project_componentwise, project_gamma, projected_step
from hapbridge.control.arc.robust import robust_gain

SEEDS = st.integers(0, 2**32 - 1)


def spd(rng, n, spread=1.0):
    """A random symmetric positive definite matrix with strong off-diagonal coupling."""
    a = rng.normal(size=(n, n))
    return a @ a.T * spread + 0.05 * np.eye(n)


def boundary_case(rng, n, fixed=0):
    """Box, an estimate with some components on faces, a true parameter inside, a gain and an update."""
    lo = rng.uniform(-5, 0, n)
    hi = lo + rng.uniform(0.5, 5, n)
    hi[:fixed] = lo[:fixed]
    theta = rng.uniform(lo, hi)
    face = rng.integers(0, 3, n)                     # 0 interior, 1 lower face, 2 upper face
    theta = np.where(face == 1, lo, np.where(face == 2, hi, theta))
    theta[:fixed] = lo[:fixed]
    true = rng.uniform(lo, hi)
    true[:fixed] = lo[:fixed]
    return lo, hi, theta, true, spd(rng, n), rng.normal(size=n) * 10


@settings(max_examples=120, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 6), fixed=st.integers(0, 2))
def test_gamma_projection_satisfies_property_7_32(seed, n, fixed):
    rng = np.random.default_rng(seed)
    fixed = min(fixed, n)
    lo, hi, theta, true, gamma, tau = boundary_case(rng, n, fixed)
    d = np.array(project_gamma(gamma, gamma @ tau, theta, lo, hi))
    value = (theta - true) @ (np.linalg.solve(gamma, d) - tau)
    assert value <= 1e-8 * (1 + np.abs(tau).sum() * np.abs(theta - true).sum())


@settings(max_examples=120, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 6), fixed=st.integers(0, 2))
def test_gamma_projection_never_points_out_of_the_box(seed, n, fixed):
    rng = np.random.default_rng(seed)
    fixed = min(fixed, n)
    lo, hi, theta, _, gamma, tau = boundary_case(rng, n, fixed)
    d = np.array(project_gamma(gamma, gamma @ tau, theta, lo, hi))
    tol = 1e-9 * (1 + np.abs(gamma @ tau).max())
    assert np.all(d[(theta >= hi)] <= tol)
    assert np.all(d[(theta <= lo)] >= -tol)
    assert np.all(d[:fixed] == 0.0)


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 5))
def test_gamma_projection_is_the_closest_feasible_direction_in_the_gamma_inverse_metric(seed, n):
    """(7.31) as a projection: no feasible direction is closer to Gamma tau in the Gamma^-1 metric."""
    rng = np.random.default_rng(seed)
    lo, hi, theta, _, gamma, tau = boundary_case(rng, n)
    g = gamma @ tau
    d = np.array(project_gamma(gamma, g, theta, lo, hi))
    gi = np.linalg.inv(gamma)
    best = (d - g) @ gi @ (d - g)
    for _ in range(200):
        cand = rng.normal(size=n) * np.abs(g).max()
        cand = np.where(theta >= hi, np.minimum(cand, 0.0), cand)
        cand = np.where(theta <= lo, np.maximum(cand, 0.0), cand)
        assert (cand - g) @ gi @ (cand - g) >= best - 1e-9 * (1 + best)


def test_one_face_gives_the_printed_formula():
    """On a single face with n^T g > 0, (7.31) prints (I - Gamma n n^T / (n^T Gamma n)) g."""
    rng = np.random.default_rng(3)
    gamma = spd(rng, 4)
    lo, hi = -np.ones(4), np.ones(4)
    theta = np.array([1.0, 0.2, -0.3, 0.1])           # on the upper face of component 0
    n = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(20):
        g = gamma @ rng.normal(size=4)
        printed = (np.eye(4) - gamma @ np.outer(n, n) / (n @ gamma @ n)) @ g
        d = project_gamma(gamma, g, theta, lo, hi)
        if g[0] > 0:
            np.testing.assert_allclose(d, printed, atol=1e-12)
        else:
            np.testing.assert_allclose(d, g, atol=0)  # pointing inwards: P(g) = g


@settings(max_examples=100, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 6))
def test_diagonal_gamma_projection_is_the_componentwise_stop(seed, n):
    rng = np.random.default_rng(seed)
    lo, hi, theta, _, _, tau = boundary_case(rng, n)
    gamma = np.diag(rng.uniform(0.1, 10.0, n))
    g = gamma @ tau
    np.testing.assert_allclose(project_gamma(gamma, g, theta, lo, hi), project_componentwise(g, theta, lo, hi),
                               atol=1e-12)


def test_componentwise_stop_breaks_7_32_with_a_full_gamma():
    """Why the estimator uses the Gamma-weighted projection (docs/arc.md section 4): with the
    RLS covariance full, stopping components at their bounds violates (7.32) in many cases."""
    rng = np.random.default_rng(11)
    violations = 0
    for _ in range(500):
        lo, hi, theta, true, gamma, tau = boundary_case(rng, 3)
        d = np.array(project_componentwise(gamma @ tau, theta, lo, hi))
        violations += (theta - true) @ (np.linalg.solve(gamma, d) - tau) > 1e-9
    assert violations > 25


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, n=st.integers(1, 6), dt=st.floats(1e-4, 1.0))
def test_discrete_projected_steps_keep_the_box(seed, n, dt):
    """Box invariant (property 4): however large the rate, every step ends inside the box."""
    rng = np.random.default_rng(seed)
    lo, hi, theta, _, gamma, _ = boundary_case(rng, n)
    for _ in range(50):
        g = gamma @ (rng.normal(size=n) * 10.0 ** rng.uniform(-3, 4))
        theta = np.array(projected_step(theta, project_gamma(gamma, g, theta, lo, hi), dt, lo, hi))
        assert np.all(theta >= lo) and np.all(theta <= hi)


def test_non_finite_rate_never_moves_the_estimate():
    assert projected_step([1.0, 2.0], [float("nan"), float("inf")], 0.1, [0.0, 0.0], [3.0, 3.0]) == [1.0, 2.0]
    assert clip_to_box([5.0, -5.0, 1.0], [0.0, 0.0, 0.0], [2.0, 2.0, 2.0]) == [2.0, 0.0, 1.0]


@settings(max_examples=120, deadline=None)
@given(seed=SEEDS, sigma=st.floats(1e-3, 1e3))
def test_robust_gain_satisfies_7_46_when_not_capped(seed, sigma):
    """s^T(u_f + phi^T theta_tilde) <= sigma and s^T u_f <= 0 for every theta_tilde of the box."""
    rng = np.random.default_rng(seed)
    p = 4
    lo = rng.uniform(-3, 0, p)
    hi = lo + rng.uniform(0.1, 4, p)
    phi_t = rng.normal(size=(2, p)) * 10.0 ** rng.uniform(-2, 2)       # phi^T (2 x p)
    k, capped = robust_gain(np.linalg.norm(phi_t), np.linalg.norm(hi - lo), sigma, np.inf)
    assert not capped
    for _ in range(20):
        s = rng.normal(size=2) * 10.0 ** rng.uniform(-4, 1)
        theta_tilde = rng.uniform(lo, hi) - rng.uniform(lo, hi)
        u = -k * s
        assert s @ u <= 0.0
        assert s @ (u + phi_t @ theta_tilde) <= sigma * (1 + 1e-9)


def test_robust_gain_is_capped_and_says_so():
    k, capped = robust_gain(100.0, 10.0, 1.0, 250.0)
    assert capped and k == 250.0
    k, capped = robust_gain(1.0, 1.0, 1.0, 250.0)
    assert not capped and k == 0.25
