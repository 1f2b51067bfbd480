"""A team of mobile manipulators holding one object, as a scenario file or a site config describes it.

One reading of the tables, for ``hapbridge sim`` (chapters 5-7, the tables at
the top level of the scenario) and for a slave site's ``[plant] kind =
"mobile-team"`` (the same tables under ``[plant]``)::

    [model]          table = "5.1" | "6.1" and any MODEL_FIELDS override
    [[robots]]       q0 = [x, y, theta, q1, q2] per robot (at least 2)
    [object]         mass_kg, inertia_kgm2, pose0 = [x, y, z, psi], grasp_points_m (N x 3), task_axes
    [environment]    damping_ns_per_m, stiffness_n_per_m, offset_n (2 each: the contact (7.4))
    [graph]          delay_s and laplacian or weights (N x N): the slaves' communication graph

:func:`parse_team` checks them (grasp rank, grasp points on the initial
end-effectors) into a :class:`TeamSetup`; :func:`build_team_sim` builds the
constrained simulator and its environment from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hapbridge.control.arc.team import AXES
from hapbridge.control.cooperative import check_grasp
from hapbridge.control.graph import Graph, graph_from_laplacian, make_graph
from hapbridge.errors import ConfigError
from hapbridge.models.mobile import MobileManipulatorParams, TeamModel
from hapbridge.validate import Table

__all__ = ["MODEL_FIELDS", "TeamSetup", "build_team_sim", "parse_graph", "parse_model", "parse_team",
           "robot_tables"]

MODEL_FIELDS = ("platform_mass_kg", "link1_mass_kg", "link2_mass_kg", "platform_inertia_kgm2",
                "link1_inertia_kgm2", "link2_inertia_kgm2", "wheel_radius_m", "half_track_m",
                "link1_length_m", "link2_length_m", "gravity_mps2")
"""Keys of ``[model]`` that override the chosen table's values."""


def parse_model(root: Table, default_table: str) -> MobileManipulatorParams:
    """The ``[model]`` table: ``table = "5.1" | "6.1"`` and any of :data:`MODEL_FIELDS` as overrides."""
    mt = root.table("model")
    table = mt.string("table", default_table, choices=["5.1", "6.1"])
    kw = {f: mt.number(f) for f in MODEL_FIELDS if mt.has(f)}
    mt.reject_unknown()
    try:
        return (MobileManipulatorParams.table_5_1 if table == "5.1" else MobileManipulatorParams.table_6_1)(**kw)
    except ConfigError as exc:
        raise ConfigError(mt.key(exc.key), exc.value, exc.rule) from None


def robot_tables(root: Table) -> list[Table]:
    """The ``[[robots]]`` array as tables ``robots[i]`` (at least two robots)."""
    robots = root.raw("robots", required=True)
    if not isinstance(robots, list) or len(robots) < 2:
        raise ConfigError(root.key("robots"), robots, "must be an array of at least 2 [[robots]] tables")
    return [Table(r, root.key(f"robots[{i}]")) for i, r in enumerate(robots)]


def parse_graph(root: Table, n: int) -> Graph:
    """``[graph]``: ``delay_s`` and exactly one of ``laplacian`` / ``weights`` (N x N), optionally ``in_degree``."""
    gt = root.table("graph")
    delay = gt.number("delay_s", nonneg=True, le=60.0)  # a delay line of that many steps is held in memory
    if gt.has("laplacian") == gt.has("weights"):
        raise ConfigError(gt.path, sorted(gt.data), "give exactly one of 'laplacian' or 'weights'")
    if gt.has("laplacian"):
        g = graph_from_laplacian(gt.matrix("laplacian", n, n, what="N x N Laplacian, L = D - W"), delay_s=delay,
                                 key=gt.path)
    else:
        g = make_graph(gt.matrix("weights", n, n, what="N x N adjacency"), delay_s=delay, key=gt.path)
    if gt.has("in_degree"):
        g = make_graph(g.weights, delay_s=delay, in_degree=gt.raw("in_degree"), key=gt.path)
    gt.reject_unknown()
    return g


@dataclass(frozen=True)
class TeamSetup:
    """A validated team: N robots rigidly holding one object against a linear environment.

    Attributes
    ----------
    params : MobileManipulatorParams
    q0 : ndarray, shape (N, 5)
    object_mass_kg, object_inertia_kgm2 : float
    object_pose0 : ndarray, shape (4,)
        ``[x, y, z, psi]`` at the environment's rest point (the task origin).
    grasp_points_m : ndarray, shape (N, 3)
        In the object frame.
    task_axes : list of str
        The two world axes of the task space (``"z"`` among them).
    environment : dict
        ``damping_ns_per_m``, ``stiffness_n_per_m``, ``offset_n`` (2 each).
    graph : Graph
    """

    params: MobileManipulatorParams
    q0: np.ndarray
    object_mass_kg: float
    object_inertia_kgm2: float
    object_pose0: np.ndarray
    grasp_points_m: np.ndarray
    task_axes: list
    environment: dict
    graph: Graph

    @property
    def n_robots(self) -> int:
        return int(self.q0.shape[0])

    def theta_e_true(self) -> list[float]:
        """The environment's true ``theta_e = [B_e0, B_e1, K_e0, K_e1, C_e0, C_e1]``."""
        e = self.environment
        return [*e["damping_ns_per_m"], *e["stiffness_n_per_m"], *e["offset_n"]]


def parse_team(root: Table, *, default_model: str = "6.1") -> TeamSetup:
    """The team tables of ``root`` (see the module docstring) into a :class:`TeamSetup`.

    Raises
    ------
    ConfigError
        Naming the dotted key (under ``root``'s path), the value and the rule.
    """
    params = parse_model(root, default_model)
    robots = robot_tables(root)
    n = len(robots)
    q0 = []
    for rt in robots:
        q0.append(rt.vector("q0", 5))
        rt.reject_unknown()
    q0 = np.array(q0)

    ot = root.table("object")
    m_o = ot.number("mass_kg", positive=True)
    i_o = ot.number("inertia_kgm2", positive=True)
    pose0 = np.array(ot.vector("pose0", 4))
    grasp = ot.matrix("grasp_points_m", n, 3, what="one [x, y, z] grasp point per robot, object frame")
    check_grasp(grasp, key=ot.key("grasp_points_m"))
    axes = ot.raw("task_axes", ["x", "z"])
    if not isinstance(axes, list) or len(axes) != 2 or len(set(axes)) != 2 or any(a not in AXES for a in axes) \
            or "z" not in axes:
        raise ConfigError(ot.key("task_axes"), axes, 'must be two distinct of "x", "y", "z", including "z"')
    ot.reject_unknown()

    et = root.table("environment")
    env = {"damping_ns_per_m": et.vector("damping_ns_per_m", 2), "stiffness_n_per_m": et.vector("stiffness_n_per_m", 2),
           "offset_n": et.vector("offset_n", 2, [0.0, 0.0])}
    et.reject_unknown()

    setup = TeamSetup(params=params, q0=q0, object_mass_kg=m_o, object_inertia_kgm2=i_o, object_pose0=pose0,
                      grasp_points_m=grasp, task_axes=axes, environment=env, graph=parse_graph(root, n))
    _check_grasp_matches(setup, root)
    return setup


def _check_grasp_matches(team: TeamSetup, root: Table) -> None:
    """The grasp points must sit on the robots' initial end-effectors (1 mm), as the simulator requires."""
    ee, _, _ = TeamModel(team.params, team.n_robots).kinematics(team.q0)
    c, s = math.cos(team.object_pose0[3]), math.sin(team.object_pose0[3])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    mismatch = np.linalg.norm(team.object_pose0[:3] + team.grasp_points_m @ rot.T - ee, axis=1)
    if mismatch.max() > 1e-3:
        i = int(np.argmax(mismatch))
        raise ConfigError(root.key(f"robots[{i}].q0"), team.q0[i].tolist(),
                          f"puts end-effector {i} {mismatch[i]:.4g} m from object.grasp_points_m[{i}] (must be within 1 mm)")


def build_team_sim(team: TeamSetup, *, dt_s: float, substeps: int = 1, drift_beta: float = 0.3):
    """The constrained simulator of the team and its environment (7.4).

    Returns
    -------
    sim : MobileSim
    environment : LinearContact
        Its ``contact_force(pose, twist)`` is the environment force sensor (assumption 5).
    """
    from hapbridge.sim_devices.mobile import LinearContact, MobileSim, ObjectSetup, RobotSetup

    axes = [AXES[a] for a in team.task_axes]
    env = team.environment
    environment = LinearContact(axes, team.object_pose0[:3], env["damping_ns_per_m"], env["stiffness_n_per_m"],
                                env["offset_n"])
    sim = MobileSim([RobotSetup(team.params, q) for q in team.q0],
                    ObjectSetup(team.object_mass_kg, team.object_inertia_kgm2, team.object_pose0, team.grasp_points_m),
                    environment=environment, dt_s=dt_s, substeps=substeps, drift_beta=drift_beta)
    return sim, environment
