"""Graph configuration, delayed signals and the synchronisation term (chapter 6)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control.graph import (
    DelayedSignals,
    consensus_term,
    graph_from_laplacian,
    is_strongly_connected,
    make_graph,
)
from hapbridge.errors import ConfigError

G1_LAPLACIAN = [[1, 0, -1], [-1, 1, 0], [0, -1, 1]]  # section 6.4: 1 hears 3, 2 hears 1, 3 hears 2


def reachability(adj: np.ndarray) -> np.ndarray:
    """Reference: transitive closure by repeated boolean matrix products."""
    n = adj.shape[0]
    r = (adj != 0) | np.eye(n, dtype=bool)
    for _ in range(n):
        r = (r.astype(int) @ r.astype(int)) > 0
    return r


def test_section_6_4_laplacian_gives_the_ring():
    g = graph_from_laplacian(G1_LAPLACIAN, delay_s=0.5)
    assert [list(g.neighbours(i)) for i in range(3)] == [[2], [0], [1]]
    np.testing.assert_array_equal(g.laplacian(), np.array(G1_LAPLACIAN, float))
    np.testing.assert_array_equal(g.in_degree, [1, 1, 1])
    assert g.max_delay_s() == 0.5


def test_not_strongly_connected_is_a_config_error_naming_the_key():
    chain = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]  # 2 hears 1, 3 hears 2, nobody hears 3 -> 1 hears nobody
    with pytest.raises(ConfigError) as exc:
        make_graph(chain, key="graph")
    assert exc.value.key == "graph.weights"
    two_islands = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]
    with pytest.raises(ConfigError, match="strongly connected") as exc:
        make_graph(two_islands, key="graph")
    assert exc.value.key == "graph.weights"
    broken = [[1, 0, -1], [-1, 1, 0], [0, 0, 0]]  # agent 3 hears nobody
    with pytest.raises(ConfigError, match="hears nobody") as exc:
        graph_from_laplacian(broken, key="graph")
    assert exc.value.key == "graph.laplacian"


@pytest.mark.parametrize("lap, rule", [
    ([[1, 0, -1], [-1, 1, 0], [0, -1, 2]], "sum to zero"),
    ([[1, 0, 1], [-1, 1, 0], [0, -1, 1]], "off-diagonal"),
    ([[1, -1], [-1, 1], [0, 0]], "square"),
])
def test_bad_laplacians_are_refused(lap, rule):
    with pytest.raises(ConfigError, match=rule) as exc:
        graph_from_laplacian(lap, key="graph")
    assert exc.value.key == "graph.laplacian"


def test_negative_delay_and_bad_degree_are_refused():
    w = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)
    with pytest.raises(ConfigError) as exc:
        make_graph(w, delay_s=-0.1)
    assert exc.value.key == "graph.delay_s"
    with pytest.raises(ConfigError) as exc:
        make_graph(w, in_degree=[1, 0, 1])
    assert exc.value.key == "graph.in_degree"


@settings(max_examples=150, deadline=None)
@given(st.integers(2, 6).flatmap(lambda n: st.lists(st.lists(st.booleans(), min_size=n, max_size=n),
                                                      min_size=n, max_size=n)))
def test_strong_connectivity_matches_transitive_closure(rows):
    adj = np.array(rows, dtype=bool)
    np.fill_diagonal(adj, False)
    expected = bool(reachability(adj).all())
    assert is_strongly_connected(adj) == expected


def test_delay_buffer_returns_the_sample_pushed_k_periods_ago():
    dt = 0.001
    buf = DelayedSignals(2, 1, dt, 0.5)
    for k in range(1000):
        buf.push(np.array([[k], [-k]], float))
    # newest is k = 999; 0.5 s ago is k = 499; 0.2505 s ago interpolates 748.5
    assert buf.read(0, 0.0)[0] == 999
    assert buf.read(0, 0.5)[0] == pytest.approx(499)
    assert buf.read(1, 0.25)[0] == pytest.approx(-749)
    assert buf.read(0, 0.2505)[0] == pytest.approx(748.5)


def test_delay_buffer_holds_the_initial_value_before_history_exists():
    buf = DelayedSignals(1, 2, 0.01, 1.0)
    buf.push(np.array([[3.0, 4.0]]))
    buf.push(np.array([[5.0, 6.0]]))
    np.testing.assert_array_equal(buf.read(0, 1.0), [3.0, 4.0])


def test_consensus_term_with_zero_delay_is_the_undelayed_laplacian_law():
    rng = np.random.default_rng(5)
    w = np.array([[0, 2.0, 1.0], [1.0, 0, 0], [0, 3.0, 0]])
    g = make_graph(w, delay_s=0.0)
    buf = DelayedSignals(3, 4, 0.001, 0.0)
    s = rng.normal(size=(3, 4))
    buf.push(s)
    for i in range(3):
        expected = -(g.laplacian() @ s)[i] / g.in_degree[i]
        np.testing.assert_allclose(consensus_term(g, i, s[i], buf.neighbours_of(g, i)), expected, atol=1e-12)


def simulate_sliding_sync(delay_s: float, steps: int = 4000, dt: float = 0.001, p: float = 2.0):
    """delta_dot = u_f - p delta (6.58) with u_f of (6.57) on G_1; returns the trajectory."""
    g = graph_from_laplacian(G1_LAPLACIAN, delay_s=delay_s)
    buf = DelayedSignals(3, 2, dt, delay_s)
    d = np.array([[1.0, -0.5], [-2.0, 0.3], [0.4, 1.0]])
    out = []
    for _ in range(steps):
        buf.push(d)
        u = np.array([consensus_term(g, i, d[i], buf.neighbours_of(g, i)) for i in range(3)])
        d = d + dt * (u - p * d)
        out.append(d.copy())
    return np.array(out), g


def test_delayed_sync_with_zero_delay_reduces_to_the_undelayed_closed_loop():
    traj, g = simulate_sliding_sync(0.0)
    d = np.array([[1.0, -0.5], [-2.0, 0.3], [0.4, 1.0]])
    lap = g.laplacian()
    ref = []
    for _ in range(traj.shape[0]):
        d = d + 0.001 * (-(lap @ d) - 2.0 * d)  # d_i = 1
        ref.append(d.copy())
    np.testing.assert_allclose(traj, np.array(ref), atol=1e-12)


def test_delayed_sync_converges_for_half_and_one_second_delays():
    for delay in (0.5, 1.0):
        traj, _ = simulate_sliding_sync(delay, steps=8000)
        start = np.abs(traj[0]).max()
        assert np.abs(traj[-1]).max() < 1e-3 * start
        assert np.abs(traj).max() <= start * 1.01  # bounded (Lyapunov-Krasovskii, Theorem 4)
    delayed, _ = simulate_sliding_sync(0.5, steps=1000)
    undelayed, _ = simulate_sliding_sync(0.0, steps=1000)
    assert np.abs(delayed - undelayed).max() > 1e-3  # the delay is really applied


def test_per_edge_delays_are_read_per_edge():
    g = graph_from_laplacian(G1_LAPLACIAN, delay_s=[[0, 0, 0.003], [0.001, 0, 0], [0, 0.0, 0]])
    buf = DelayedSignals(3, 1, 0.001, g.max_delay_s())
    for k in range(10):
        buf.push(np.array([[k], [10 + k], [20 + k]], float))
    assert buf.neighbours_of(g, 0)[2][0] == 29 - 3   # 1 hears 3, 3 ms late
    assert buf.neighbours_of(g, 1)[0][0] == 9 - 1    # 2 hears 1, 1 ms late
    assert buf.neighbours_of(g, 2)[1][0] == 19       # 3 hears 2, no delay


@pytest.mark.parametrize("delay", [0.0, 0.0025, 0.5, [[0, 0.3, 0.0015], [0.001, 0, 0.002], [0.004, 0.0007, 0]]])
def test_batched_consensus_equals_the_per_agent_term(delay):
    """DelayedConsensus (all agents at once) == consensus_term of each agent, during
    the start-up hold, on exact and interpolated lags, with per-edge delays and weights."""
    from hapbridge.control.graph import DelayedConsensus

    weights = [[0, 2.0, 0.5], [1.0, 0, 3.0], [0.7, 0.2, 0]]
    g = make_graph(weights, delay_s=delay if isinstance(delay, float) else np.array(delay),
                   in_degree=[2.5, 4.0, 0.9])
    dt = 0.001
    buf = DelayedSignals(3, 2, dt, g.max_delay_s())
    op = DelayedConsensus(g)
    rng = np.random.default_rng(5)
    for k in range(700):
        s = rng.normal(size=(3, 2))
        buf.push(s)
        ref = np.array([consensus_term(g, i, s[i], buf.neighbours_of(g, i)) for i in range(3)])
        np.testing.assert_allclose(op(s, buf), ref, rtol=1e-12, atol=1e-12)
        ref0 = np.array([consensus_term(g, i, np.zeros(2), buf.neighbours_of(g, i)) for i in range(3)])
        np.testing.assert_allclose(op(np.zeros((3, 2)), buf), ref0, rtol=1e-12, atol=1e-12)
