"""Communication graphs between cooperating agents and delayed neighbour signals.

A graph of ``N`` agents is held as a weighted adjacency matrix ``W`` (``W[i, j]
= w_ij > 0`` when agent ``i`` hears agent ``j``), its in-degrees ``d_i`` and one
constant delay ``T_d`` per edge (chapter 6 assumes the same delay on every
link, assumption 4; per-edge delays are allowed here). The Laplacian of section
6.4 is ``L = D - W``; :func:`graph_from_laplacian` reads one.

The synchronisation terms of chapter 6 -- (6.23), (6.44), (6.57) -- are all

    u_i = sum_j (w_ij / d_i) [s_j(t - T_ij) - s_i(t)]

for some shared signal ``s``; :func:`consensus_term` evaluates it (one
agent), :class:`DelayedConsensus` for all agents at once, and
:class:`DelayedSignals` keeps the history it needs (a fixed ring buffer per
agent, explicit ``dt``, no clock).

Pure math: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hapbridge.errors import ConfigError
from hapbridge.validate import check_array, check_number


@dataclass(frozen=True)
class Graph:
    """A directed weighted communication graph.

    Attributes
    ----------
    weights : ndarray, shape (N, N)
        ``weights[i, j] = w_ij`` >= 0, nonzero when agent ``i`` receives the
        signal of agent ``j``; the diagonal is zero.
    in_degree : ndarray, shape (N,)
        ``d_i`` > 0, the normalisation of agent ``i``'s term (section 6.4 uses
        ``d_i = sum_j w_ij = 1``).
    delay_s : ndarray, shape (N, N)
        Delay ``T_ij`` (s) of the edge ``j -> i``; ignored where there is no edge.
    """

    weights: np.ndarray
    in_degree: np.ndarray
    delay_s: np.ndarray

    def __post_init__(self) -> None:
        nb = tuple(tuple(int(j) for j in np.flatnonzero(self.weights[i] > 0)) for i in range(self.weights.shape[0]))
        object.__setattr__(self, "_neighbours", nb)

    @property
    def n_agents(self) -> int:
        return int(self.weights.shape[0])

    def laplacian(self) -> np.ndarray:
        """``L = diag(sum_j w_ij) - W``, shape (N, N)."""
        return np.diag(self.weights.sum(axis=1)) - self.weights

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Indices ``j`` with ``w_ij > 0`` (the agents ``i`` hears)."""
        return self._neighbours[i]

    def max_delay_s(self) -> float:
        mask = self.weights > 0
        return float(self.delay_s[mask].max()) if mask.any() else 0.0


def is_strongly_connected(weights: np.ndarray) -> bool:
    """True when every agent is reachable from every other along edges ``j -> i``.

    Parameters
    ----------
    weights : ndarray, shape (N, N)
        Adjacency (nonzero = edge).
    """
    a = np.asarray(weights) != 0
    n = a.shape[0]
    for adj in (a, a.T):  # reachability from agent 0 forwards and backwards
        seen = np.zeros(n, dtype=bool)
        seen[0] = True
        frontier = [0]
        while frontier:
            k = frontier.pop()
            for m in np.flatnonzero(adj[:, k]):
                if not seen[m]:
                    seen[m] = True
                    frontier.append(int(m))
        if not seen.all():
            return False
    return True


def make_graph(weights, *, delay_s=0.0, in_degree=None, key: str = "graph") -> Graph:
    """Validate a weighted adjacency and build a :class:`Graph`.

    Parameters
    ----------
    weights : array_like, shape (N, N)
        ``w_ij`` >= 0, zero diagonal.
    delay_s : float or array_like, shape (N, N)
        Edge delays ``T_ij`` (s), >= 0.
    in_degree : array_like, shape (N,), optional
        ``d_i``; default ``sum_j w_ij``.
    key : str
        Dotted scenario key named in errors.

    Raises
    ------
    ConfigError
        Wrong shape, negative or non-finite entries, self loops, an agent that
        hears nobody, or a graph that is not strongly connected (Theorem 1 of
        chapter 6 needs it).
    """
    shown = np.asarray(weights).tolist() if isinstance(weights, np.ndarray) else weights  # one-line messages
    try:
        w = np.asarray(weights, dtype=float)
    except ValueError:
        raise ConfigError(f"{key}.weights", shown, "must be a square N x N matrix") from None
    if w.ndim != 2 or w.shape[0] != w.shape[1] or w.shape[0] < 1:
        raise ConfigError(f"{key}.weights", shown, "must be a square N x N matrix")
    n = w.shape[0]
    w = check_array(f"{key}.weights", weights, (n, n), nonneg=True)
    if np.any(np.diag(w) != 0):
        raise ConfigError(f"{key}.weights", shown, "must have a zero diagonal (no self loops)")
    try:
        d = np.broadcast_to(np.asarray(delay_s, dtype=float), (n, n)).copy()
    except ValueError:
        raise ConfigError(f"{key}.delay_s", delay_s, f"must be a number or an {n} x {n} matrix") from None
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ConfigError(f"{key}.delay_s", delay_s, "delays must be finite and >= 0")
    if n > 1:
        silent = [i for i in range(n) if not np.any(w[i] > 0)]
        if silent:
            raise ConfigError(f"{key}.weights", shown, f"agent {silent[0] + 1} hears nobody (zero row)")
        if not is_strongly_connected(w):
            raise ConfigError(f"{key}.weights", shown, "graph must be strongly connected (chapter 6, Theorem 1)")
    if in_degree is None:
        deg = w.sum(axis=1) if n > 1 else np.ones(1)
    else:
        deg = check_array(f"{key}.in_degree", in_degree, (n,), positive=True)
    return Graph(weights=w, in_degree=deg, delay_s=d)


def graph_from_laplacian(laplacian, *, delay_s=0.0, in_degree=None, key: str = "graph") -> Graph:
    """Build a :class:`Graph` from a Laplacian ``L = D - W`` (section 6.4).

    Raises
    ------
    ConfigError
        When ``L`` is not square, has positive off-diagonal entries or rows that
        do not sum to zero, or the graph is not strongly connected.
    """
    shown = np.asarray(laplacian).tolist() if isinstance(laplacian, np.ndarray) else laplacian
    try:
        lap = np.asarray(laplacian, dtype=float)
    except ValueError:
        raise ConfigError(f"{key}.laplacian", shown, "must be a square N x N matrix") from None
    if lap.ndim != 2 or lap.shape[0] != lap.shape[1]:
        raise ConfigError(f"{key}.laplacian", shown, "must be a square N x N matrix")
    off = lap - np.diag(np.diag(lap))
    if np.any(off > 0):
        raise ConfigError(f"{key}.laplacian", shown, "off-diagonal entries must be <= 0")
    if not np.allclose(lap.sum(axis=1), 0.0, atol=1e-9):
        raise ConfigError(f"{key}.laplacian", shown, "rows must sum to zero (L = D - W)")
    try:
        return make_graph(-off, delay_s=delay_s, in_degree=in_degree, key=key)
    except ConfigError as exc:
        if exc.key != f"{key}.weights":
            raise
        # errors about the weights are really about the Laplacian the user wrote
        shown = lap.tolist()
        raise ConfigError(f"{key}.laplacian", shown, exc.rule) from None


def consensus_term(graph: Graph, i: int, own, delayed_neighbours) -> np.ndarray:
    """The delayed synchronisation input of agent ``i``, (6.23) / (6.44) / (6.57).

    ``u_i = sum_j (w_ij / d_i) [s_j(t - T_ij) - s_i(t)]``

    Parameters
    ----------
    graph : Graph
    i : int
        Agent index (0-based).
    own : ndarray, shape (m,)
        ``s_i(t)``.
    delayed_neighbours : mapping j -> ndarray, shape (m,)
        ``s_j(t - T_ij)`` for every neighbour ``j`` of ``i``.

    Returns
    -------
    ndarray, shape (m,)
    """
    own = np.asarray(own, dtype=float)
    u = np.zeros_like(own)
    w = graph.weights[i]
    for j in graph.neighbours(i):
        u += w[j] * (np.asarray(delayed_neighbours[j], dtype=float) - own)
    return u / graph.in_degree[i]


class DelayedSignals:
    """History of one vector signal per agent, read back ``T`` seconds late.

    A ring buffer of ``ceil(max_delay / dt) + 1`` samples per agent; reads
    interpolate linearly between stored samples. Before a delayed sample exists
    the oldest stored sample is returned (the agents start at rest, so this is
    the initial value; a real link delivers nothing and the receiver holds its
    initial knowledge).

    Parameters
    ----------
    n_agents : int
    dim : int
        Signal length ``m``.
    dt_s : float
        Sample period (s); :meth:`push` must be called once per period.
    max_delay_s : float
        Largest delay that will be read.
    """

    def __init__(self, n_agents: int, dim: int, dt_s: float, max_delay_s: float) -> None:
        check_number("dt_s", dt_s, positive=True)
        check_number("max_delay_s", max_delay_s, nonneg=True)
        self.dt_s = float(dt_s)
        self.size = int(np.ceil(max_delay_s / dt_s - 1e-9)) + 2
        self.buf = np.zeros((self.size, n_agents, dim))
        self.count = 0  # samples pushed so far
        self.head = -1  # index of the newest sample

    def push(self, values) -> None:
        """Store the current sample of every agent, shape (N, m)."""
        self.head = (self.head + 1) % self.size
        self.buf[self.head] = values
        self.count += 1

    def _slots(self, delay_s: float) -> tuple[int, int | None, float]:
        """Ring slots and weight for ``t - delay_s``: the value is
        ``(1 - frac) buf[a] + frac buf[b]`` (``b`` is None when no blend is
        needed); before the history starts the oldest sample is held."""
        if self.count == 0:
            raise RuntimeError("no sample pushed yet")
        lag = delay_s / self.dt_s
        k = int(math.floor(lag + 1e-9))
        frac = lag - k
        available = min(self.count, self.size) - 1
        if k >= available:
            return (self.head - available) % self.size, None, 0.0
        if frac < 1e-9:
            return (self.head - k) % self.size, None, 0.0
        return (self.head - k) % self.size, (self.head - k - 1) % self.size, frac

    def read(self, agent: int, delay_s: float) -> np.ndarray:
        """``s_agent(t - delay_s)``, where ``t`` is the time of the newest push."""
        a, b, frac = self._slots(delay_s)
        if b is None:
            return self.buf[a, agent].copy()
        return (1.0 - frac) * self.buf[a, agent] + frac * self.buf[b, agent]

    def read_all(self, delay_s: float) -> np.ndarray:
        """``s_j(t - delay_s)`` of every agent, shape (N, m); same rules as :meth:`read`."""
        a, b, frac = self._slots(delay_s)
        if b is None:
            return self.buf[a].copy()
        return (1.0 - frac) * self.buf[a] + frac * self.buf[b]

    def neighbours_of(self, graph: Graph, i: int) -> dict[int, np.ndarray]:
        """``{j: s_j(t - T_ij)}`` for the neighbours of agent ``i``."""
        return {j: self.read(j, graph.delay_s[i, j]) for j in graph.neighbours(i)}


class DelayedConsensus:
    """:func:`consensus_term` of every agent at once: ``u (N, m)`` with

    ``u_i = sum_j (w_ij / d_i) s_j(t - T_ij) - (sum_j w_ij / d_i) s_i(t)``,

    the same sum as (6.23) / (6.44) / (6.57), regrouped: the edges are grouped
    by delay once, and each group is one ``(N, N) @ (N, m)`` product of the
    normalised weights with the bus read at that delay. Each agent still uses
    only its neighbours' delayed signals (the other weights are zero).

    Parameters
    ----------
    graph : Graph
    """

    def __init__(self, graph: Graph) -> None:
        mask = graph.weights > 0
        w = np.where(mask, graph.weights, 0.0) / graph.in_degree[:, None]
        delays = sorted({float(d) for d in graph.delay_s[mask]})
        self.groups = [(d, np.where(mask & (graph.delay_s == d), w, 0.0)) for d in delays]
        self.self_weight = w.sum(axis=1)[:, None]
        self._minus_self_weight = -self.self_weight      # negated once, not every period

    def __call__(self, own, bus: DelayedSignals) -> np.ndarray:
        """``u`` (N, m) from the agents' current signals ``own`` (N, m) and the bus.

        ``own = 0`` gives the pure delayed average (the velocity consensus (6.44)).
        """
        u = self._minus_self_weight * own
        for d, wd in self.groups:
            u += wd @ bus.read_all(d)
        return u
