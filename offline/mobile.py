"""Runner for ``kind = "mobile"`` scenarios: cooperative mobile manipulators (chapters 5-6).

``hapbridge sim scenarios/ch6_scenario1.toml --out out/ch6s1`` reads the
scenario, builds the constrained multi-robot simulator
(:mod:`hapbridge.sim_devices.mobile`), runs the chapter-5 adaptive
backstepping or the chapter-6 cooperative controller at ``run.dt_s`` on every
robot (each controller sees only its robot's sensors, the graph's delayed
messages and the shared task), then writes ``summary.json``, PNG figures like
figures 5.2-5.5 / 6.5-6.14 and ``run.rrd`` (scalar series plus a 3-D view of
bases, arms, object and grasp-force arrows, logged after the run at
``run.rrd_hz``).

Example::

    hapbridge sim scenarios/ch5_two_robots.toml --out out/ch5 --duration 20

Scenario schema: see the shipped ``scenarios/ch5_two_robots.toml`` and
``scenarios/ch6_scenario1.toml`` (every key is commented there) and
docs/mobile_control.md. Every key is validated; unknown keys, wrong shapes, a
graph that is not strongly connected and a singular grasp are
:class:`~hapbridge.errors.ConfigError` (the CLI exits 2).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.control.adaptive import parameter_box
from hapbridge.control.backstepping import (
    BacksteppingController,
    BacksteppingGains,
    heading_rate_target,
    kinematic_target,
)
from hapbridge.control.cooperative import (
    CooperativeGains,
    CooperativeTeam,
    check_grasp,
    grasp_matrix,
    platform_tracking_velocity,
)
from hapbridge.control.graph import DelayedConsensus, DelayedSignals, Graph, graph_from_laplacian, make_graph
from hapbridge.errors import ConfigError, DeviceCommandError
from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams, TeamModel
from hapbridge.offline import MAX_STEPS
from hapbridge.offline.progress import Progress
from hapbridge.outputs import write_json
from hapbridge.sim_devices.mobile.team_setup import parse_model, robot_tables
from hapbridge.validate import Table, check_number

CONTROLLERS = {
    5: ("backstepping",),
    6: ("cooperative", "cooperative-consensus"),
}
"""Controllers per chapter: ``cooperative`` tracks the platform trajectories in
the null space, ``cooperative-consensus`` uses the delayed velocity consensus
(6.44) instead."""


# --- configuration -----------------------------------------------------------


@dataclass
class MobileScenario:
    """A validated mobile scenario (all SI units)."""

    chapter: int
    title: str
    duration_s: float
    dt_s: float
    record_hz: float
    rrd_hz: float
    controller: str
    params: MobileManipulatorParams
    q0: np.ndarray                  # (N, 5)
    estimate_scale: np.ndarray      # (N,)
    bound_rel: float
    object_mass_kg: float
    object_inertia_kgm2: float
    object_pose0: np.ndarray        # (4,)
    traj_start_m: np.ndarray        # (2,)
    traj_z_m: float
    ee_offsets_m: np.ndarray        # (N, 3)
    platform_offsets_m: np.ndarray  # (N, 2)
    backstepping: BacksteppingGains | None = None
    max_correction_mps: float | None = None
    cooperative: CooperativeGains | None = None
    graph: Graph | None = None
    substeps: int = 1
    drift_beta: float = 0.3
    baumgarte_omega_rps: float | None = None
    transient_s: float = 10.0
    sliding_transient_s: float = 5.0
    snapshot_times_s: tuple = (4.0, 12.0)
    m_hat_period_s: float = 0.01

    @property
    def n_robots(self) -> int:
        return int(self.q0.shape[0])


def _vector(t: Table, name: str, n: int, default: Any = ...) -> np.ndarray:
    v = t.raw(name, default)
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(t.key(name), v, f"must be a list of {n} numbers")
    return np.array([check_number(t.key(name), x) for x in v])


def _parse_run(run: Table, overrides: dict) -> tuple:
    """``[run]``: duration (or ``--duration``), period, sampling rates, the simulator's settings,
    the transients and the snapshot times."""
    duration = run.number("duration_s", positive=True)
    if overrides.get("duration_s") is not None:
        duration = check_number("--duration", overrides["duration_s"], positive=True)
    dt = run.number("dt_s", 1e-3, positive=True, le=0.01)
    if duration / dt > MAX_STEPS:
        raise ConfigError("run.duration_s", duration, f"gives {duration / dt:.3g} steps; the limit is {MAX_STEPS:g}")
    record_hz = run.number("record_hz", 100.0, positive=True)
    rrd_hz = run.number("rrd_hz", 30.0, positive=True)
    substeps = run.integer("substeps", 1, minimum=1, maximum=20)
    drift_beta = run.number("drift_beta", 0.3, nonneg=True, le=1.0)     # simulator's discrete drift correction
    baumgarte = run.number("baumgarte_omega_rps", None, nonneg=True) if run.has("baumgarte_omega_rps") else None
    transient = run.number("transient_s", 10.0, nonneg=True)
    sliding_transient = run.number("sliding_transient_s", 5.0, nonneg=True)
    m_hat_period = run.number("m_hat_period_s", 0.01, positive=True)
    snaps = run.raw("snapshot_times_s", [4.0, 12.0])
    if not isinstance(snaps, list) or not snaps:
        raise ConfigError(run.key("snapshot_times_s"), snaps, "must be a non-empty list of times (s)")
    snaps = tuple(check_number(run.key("snapshot_times_s"), s, nonneg=True) for s in snaps)
    run.refuse_old("controller", "controller.mode")
    run.reject_unknown()
    return (duration, dt, record_hz, rrd_hz, substeps, drift_beta, baumgarte, transient, sliding_transient,
            m_hat_period, snaps)


def parse_scenario(data: dict, overrides: dict | None = None) -> MobileScenario:
    """Validate a ``kind = "mobile"`` scenario table; apply CLI overrides.

    Raises
    ------
    ConfigError
        Naming the dotted key, the value and the rule.
    """
    overrides = overrides or {}
    root = Table(data)
    root.string("kind", choices=["mobile"])
    root.integer("version", 1, minimum=1, maximum=1)
    title = root.string("title", "")
    chapter = root.integer("chapter", minimum=5, maximum=6)

    (duration, dt, record_hz, rrd_hz, substeps, drift_beta, baumgarte, transient, sliding_transient, m_hat_period,
     snaps) = _parse_run(root.table("run"), overrides)
    root.refuse_old("backstepping", "the gains in the [controller] table (with mode = \"backstepping\")")
    root.refuse_old("cooperative", "the gains in the [controller] table (with mode = \"cooperative\")")
    ctrl = root.table("controller", required=False)
    controller = ctrl.string("mode", CONTROLLERS[chapter][0])
    if overrides.get("controller") is not None:
        controller = overrides["controller"]
    if controller not in CONTROLLERS[chapter]:
        raise ConfigError("controller.mode" if overrides.get("controller") is None else "--controller",
                          controller, f"must be one of {list(CONTROLLERS[chapter])} for chapter {chapter}")

    params = parse_model(root, "5.1" if chapter == 5 else "6.1")
    robots = robot_tables(root)
    n = len(robots)
    if chapter == 5 and n != 2:
        raise ConfigError("robots", f"{n} robots", "chapter 5 is two robots")
    q0 = []
    scales = []
    for rt in robots:
        q0.append(_vector(rt, "q0", 5))
        scales.append(rt.number("estimate_scale", 0.5, positive=True))
        rt.reject_unknown()
    q0 = np.array(q0)

    est = root.table("estimate", required=False)
    bound_rel = est.number("bound_rel", 3.0, positive=True)
    est.reject_unknown()

    ot = root.table("object")
    m_o = ot.number("mass_kg", positive=True)
    i_o = ot.number("inertia_kgm2", positive=True)
    pose0 = _vector(ot, "pose0", 4)
    ot.reject_unknown()

    tt = root.table("trajectory")
    start = _vector(tt, "start_m", 2, [1.0, 1.0])
    z = tt.number("z_m")
    tt.reject_unknown()

    ft = root.table("formation")
    ee_off = ft.matrix("ee_offsets_m", n, 3, what="one [x, y, z] offset per robot")
    # the grasp points relative to the object centre: the offsets minus their centroid
    check_grasp(ee_off - ee_off.mean(axis=0), key="formation.ee_offsets_m")
    if chapter == 6 or ft.has("platform_offsets_m"):
        pf_off = ft.matrix("platform_offsets_m", n, 2, what="one [x, y] offset per robot")
    else:  # chapter 5: each platform's desired path keeps its initial offset to its end-effector's
        pf_off = None
    ft.reject_unknown()

    if pf_off is None:
        kin = MobileManipulatorModel(params)
        pf_off = np.array([q[0:2] - kin.ee_position(q)[0:2] + ee_off[i, 0:2] for i, q in enumerate(q0)])
    sc = MobileScenario(chapter=chapter, title=title, duration_s=duration, dt_s=dt, record_hz=record_hz,
                        rrd_hz=rrd_hz, controller=controller, params=params, q0=q0,
                        estimate_scale=np.array(scales), bound_rel=bound_rel, object_mass_kg=m_o,
                        object_inertia_kgm2=i_o, object_pose0=pose0, traj_start_m=start, traj_z_m=z,
                        ee_offsets_m=ee_off, platform_offsets_m=pf_off if pf_off is not None else np.zeros((n, 2)),
                        substeps=substeps,
                        drift_beta=drift_beta, baumgarte_omega_rps=baumgarte, transient_s=transient,
                        sliding_transient_s=sliding_transient, snapshot_times_s=snaps,
                        m_hat_period_s=m_hat_period)

    if chapter == 5:
        _parse_backstepping(sc, ctrl, data)
    else:
        _parse_cooperative(sc, ctrl, root.table("graph"), data)
    root.reject_unknown()
    return sc


def _gains(cls, t: Table, *, positive: tuple[str, ...]):
    """A gains dataclass from ``t``: one number per field, the field's default where the key is
    absent, > 0 for the fields in ``positive`` and >= 0 for the others."""
    return cls(**{f.name: t.number(f.name, f.default, **({"positive": True} if f.name in positive else {"nonneg": True}))
                  for f in dataclasses.fields(cls)})


def _parse_backstepping(sc: MobileScenario, bt: Table, data: dict) -> None:
    """Chapter 5's ``[controller]`` gains (:class:`BacksteppingGains`)."""
    # heading_gain_per_s = 0: the printed law
    sc.backstepping = _gains(BacksteppingGains, bt, positive=("kinematic_gain", "k1", "gamma"))
    mc = bt.raw("max_correction_mps", 1.0)
    sc.max_correction_mps = None if mc is False else check_number(bt.key("max_correction_mps"), mc, positive=True)
    bt.reject_unknown()
    if "graph" in data:
        raise ConfigError("graph", data["graph"], "is a chapter-6 table; not allowed with chapter = 5")


def _parse_cooperative(sc: MobileScenario, ct: Table, gt: Table, data: dict) -> None:
    """Chapter 6's ``[controller]`` gains (:class:`CooperativeGains`) and the team's ``[graph]``."""
    n = sc.n_robots
    sc.cooperative = _gains(CooperativeGains, ct, positive=("k", "gamma", "k_a", "k_null"))
    ct.reject_unknown()
    if isinstance(gt.data.get("delay_s"), list):  # per-edge delays T_ij (s), N x N
        delay = gt.matrix("delay_s", n, n, what="per-edge delays T_ij (s), or one number")
        if np.any(delay < 0):
            raise ConfigError("graph.delay_s", delay.tolist(), "delays must be >= 0")
    else:
        delay = gt.number("delay_s", nonneg=True)
    if gt.has("laplacian") == gt.has("weights"):
        raise ConfigError("graph", sorted(gt.data), "give exactly one of 'laplacian' or 'weights'")
    if gt.has("laplacian"):
        mat = gt.matrix("laplacian", n, n, what="N x N Laplacian, L = D - W")
        sc.graph = graph_from_laplacian(mat, delay_s=delay, key="graph")
    else:
        mat = gt.matrix("weights", n, n, what="N x N adjacency, w_ij > 0 when i hears j")
        sc.graph = make_graph(mat, delay_s=delay, key="graph")
    if gt.has("in_degree"):
        deg = gt.raw("in_degree")
        sc.graph = make_graph(sc.graph.weights, delay_s=delay, in_degree=deg, key="graph")
    gt.reject_unknown()
    if "backstepping" in data:
        raise ConfigError("backstepping", data["backstepping"], "is a chapter-5 table; not allowed with chapter = 6")


# --- desired motion ------------------------------------------------------------


def thesis_trajectory(t: float, start_m, z_m: float):
    """The desired path of sections 5.3 / 6.4 and its derivatives.

    ``x = 0.1 t - 0.05 cos t + 0.05 + x0``, ``y = 0.1 t + 0.05 sin t + y0``,
    ``z = z_m``.

    Returns
    -------
    pos, vel, acc : ndarray, shape (3,) each (m, m/s, m/s^2)
    """
    s, c = math.sin(t), math.cos(t)
    pos = np.array([0.1 * t - 0.05 * c + 0.05 + start_m[0], 0.1 * t + 0.05 * s + start_m[1], z_m])
    vel = np.array([0.1 + 0.05 * s, 0.1 + 0.05 * c, 0.0])
    acc = np.array([0.05 * c, -0.05 * s, 0.0])
    return pos, vel, acc


# --- the run -------------------------------------------------------------------


@dataclass
class Recording:
    """Decimated time series of a run (shapes: K samples, N robots)."""

    t: list = field(default_factory=list)
    q: list = field(default_factory=list)            # (K, N, 5)
    eta: list = field(default_factory=list)          # (K, N, 4)
    ee: list = field(default_factory=list)           # (K, N, 3)
    ee_d: list = field(default_factory=list)         # (K, N, 3)
    base_d: list = field(default_factory=list)       # (K, N, 2)
    base_vel_d: list = field(default_factory=list)   # (K, 2)
    obj: list = field(default_factory=list)          # (K, 4)
    obj_d: list = field(default_factory=list)        # (K, 3)
    grasp_force: list = field(default_factory=list)  # (K, N, 3) EE -> object
    internal: list = field(default_factory=list)     # (K, 3N)
    tau: list = field(default_factory=list)          # (K, N, 4)
    sliding: list = field(default_factory=list)      # (K, N, m): e_x (ch 6) or eta_e (ch 5)
    eta_ref: list = field(default_factory=list)      # (K, N, 4): eta_c (ch 5) or eta_r (ch 6)
    theta_err: list = field(default_factory=list)    # (K, N): |theta_hat - theta| / |theta|
    theta_norm: list = field(default_factory=list)   # (K, N): |theta_hat|

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.__dict__.items()}


@dataclass
class RunResult:
    """Arrays of a finished run and its counters."""

    rec: dict
    steps: int
    wall_s: float
    cost_s: dict                    # model / controller / constraint solve totals
    constraint_violation_max: float
    nonholonomic_violation_max: float
    nonfinite_values: int
    sliding_max_after: np.ndarray   # (N,)
    theta_norm_max: np.ndarray      # (N,)
    stopped_early: str | None = None


def _wrong_estimate(params: MobileManipulatorParams, scale: float) -> MobileManipulatorParams:
    """The robot the controller believes in: the true geometry, every mass and inertia x ``scale``."""
    return params.with_inertia_scale(scale)


class _Chapter5:
    """One period of chapter 5's backstepping controllers, robot by robot (each tracks its own
    end-effector path; the estimates are per robot)."""

    slide_dim = 4

    def __init__(self, sc: MobileScenario, model: MobileManipulatorModel, wrong_models, box, e_inv) -> None:
        self.sc, self.model, self.e_inv = sc, model, e_inv
        self.heading_gain = sc.backstepping.heading_gain_per_s
        self.ctrls = [BacksteppingController(w.parameters(), sc.backstepping, bounds=box) for w in wrong_models]

    def estimates(self) -> np.ndarray:
        """Current parameter estimates, shape (N, p)."""
        return np.array([c.p_hat for c in self.ctrls])

    def ee_desired(self, pos1: np.ndarray) -> np.ndarray:
        return pos1 + self.sc.ee_offsets_m

    def step(self, k: int, sim, pos, vel, acc, taus: np.ndarray, cost: dict, perf) -> tuple:
        """The torques of every robot into ``taus``; returns (sliding vectors, reference velocities)."""
        sc, model = self.sc, self.model
        n, dt = sc.n_robots, sc.dt_s
        slide = np.zeros((n, self.slide_dim))
        eta_ref = np.zeros((n, 4))
        for i, s in enumerate(sim.sensors()):
            t0 = perf()
            q, eta = s.q, s.eta
            delta = model.task_jacobian(q)
            p = model.ee_position(q)
            t1 = perf()
            target = kinematic_target(vel[0:2], pos + sc.ee_offsets_m[i], vel, p,
                                      sc.backstepping.kinematic_gain, sc.max_correction_mps)
            model_time = [0.0]

            def regressor(xi, xi_dot, q=q, model_time=model_time):
                r0 = perf()
                y = model.regressor(q, xi, xi_dot)
                model_time[0] += perf() - r0
                return y

            omega_c = (heading_rate_target(vel[0:2], acc[0:2], float(q[2]), self.heading_gain)
                       if self.heading_gain > 0 else None)
            tau_bar = self.ctrls[i].step(delta=delta, target=target, eta=eta, regressor=regressor, dt_s=dt,
                                         omega_target=omega_c)
            taus[i] = self.e_inv @ tau_bar
            t2 = perf()
            cost["model_s"] += (t1 - t0) + model_time[0]
            cost["controller_s"] += (t2 - t1) - model_time[0]
            slide[i] = self.ctrls[i].eta_e
            eta_ref[i] = self.ctrls[i].eta_c
        return slide, eta_ref


class _Chapter6:
    """One period of chapter 6's cooperative team: every sliding vector first (pushed to the
    delayed graph), then every torque, all robots batched."""

    slide_dim = 3

    def __init__(self, sc: MobileScenario, model: MobileManipulatorModel, wrong_models, box, e_inv) -> None:
        n, dt = sc.n_robots, sc.dt_s
        self.sc, self.model, self.wrong_models = sc, model, wrong_models
        self.team = CooperativeTeam(np.array([w.parameters() for w in wrong_models]), sc.cooperative, bounds=box)
        max_delay = sc.graph.max_delay_s()
        self.ex_bus = DelayedSignals(n, 3, dt, max_delay)
        self.vp_bus = DelayedSignals(n, 2, dt, max_delay)
        self.consensus = sc.controller == "cooperative-consensus"
        self.m_hat_every = max(1, int(round(sc.m_hat_period_s / dt)))
        self.m_hat_all = np.zeros((n, 4, 4))
        self.m_hat_inv_all = np.zeros((n, 4, 4))
        self.team_model = TeamModel(sc.params, n)             # the same known geometry, batched
        self.sync = DelayedConsensus(sc.graph)
        self.zeros_n2 = np.zeros((n, 2))
        offsets_obj = sc.ee_offsets_m.mean(axis=0)
        grasp_pts = sc.ee_offsets_m - offsets_obj
        self.ee_d_offsets = offsets_obj + grasp_pts           # X_ma^d = X_o^d + sigma_i
        g_pinv = np.linalg.pinv(grasp_matrix(grasp_pts))      # G^* of (6.51), constant: the desired yaw is 0
        # G^* h_o^d with h_o^d = [m_o a_x, m_o a_y, m_o (a_z + g), I_o * 0] (desired yaw 0)
        self.g_pinv_acc = g_pinv[:, 0:3] * sc.object_mass_kg
        self.e_inv_t = np.ascontiguousarray(e_inv.T)
        self.gravity = sc.params.gravity_mps2

    def estimates(self) -> np.ndarray:
        """Current parameter estimates, shape (N, p)."""
        return self.team.theta_hat

    def ee_desired(self, pos1: np.ndarray) -> np.ndarray:
        return pos1 + self.ee_d_offsets

    def step(self, k: int, sim, pos, vel, acc, taus: np.ndarray, cost: dict, perf) -> tuple:
        """The torques of every robot into ``taus``; returns (sliding vectors, reference velocities)."""
        sc, model, team, n, dt = self.sc, self.model, self.team, self.sc.n_robots, self.sc.dt_s
        t0 = perf()
        sensed = sim.team_sensors()                  # every robot's RobotSensors, stacked
        q_all, eta_all = sensed.q, sensed.eta
        x_all, j_all, jp_all = self.team_model.kinematics(q_all)   # closed forms (A.3), all robots
        if k % self.m_hat_every == 0:  # the inertia estimate weights J_o; it changes slowly
            for i, q in enumerate(q_all):
                hq = model.H(q)
                self.m_hat_all[i] = hq.T @ self.wrong_models[i].mass_matrix(q) @ hq
            self.m_hat_inv_all[:] = np.linalg.inv(self.m_hat_all)
        t1 = perf()
        cost["model_s"] += t1 - t0
        # load distribution h^d = G^+ h_o^d (6.51), h_o^d = M_o X_o_dd^d + C_o (6.49)
        h_d_all = (self.g_pinv_acc @ (acc[0], acc[1], acc[2] + self.gravity)).reshape(n, 3)
        h_all = -sensed.ee_force_n                    # force EE -> object
        slide = team.sliding(eta=eta_all, j=j_all, x_ma=x_all, x_ma_d=pos + self.ee_d_offsets,
                             x_ma_d_dot=vel, h=h_all, h_d=h_d_all, dt_s=dt)
        self.ex_bus.push(slide)
        tau_sm = self.sync(slide, self.ex_bus)                  # (6.23) for every agent
        if self.consensus:
            # sum_j (w_ij/d_i) X_pj_dot(t - T_d): (6.44) as a reference velocity, which the
            # null-space loop tracks with gain k_null (the "- X_pi_dot" of (6.44))
            self.vp_bus.push(np.matmul(jp_all, eta_all[:, :, None])[:, :, 0])
            vp_ref = self.sync(self.zeros_n2, self.vp_bus)
        else:
            vp_ref = platform_tracking_velocity(vel[0:2], pos[0:2] + sc.platform_offsets_m,
                                                q_all[:, 0:2], sc.cooperative.k_bp)
        mt = [0.0]

        def regressor(xi, xi_dot, mt=mt, q_all=q_all):
            r0 = perf()
            y = self.team_model.regressor(q_all, xi, xi_dot)
            mt[0] += perf() - r0
            return y

        tau_bar = team.torque(eta=eta_all, j=j_all, jp=jp_all, m_hat=self.m_hat_all, m_hat_inv=self.m_hat_inv_all,
                              h_d=h_d_all, vp_ref=vp_ref, tau_sm=tau_sm, regressor=regressor, dt_s=dt)
        np.matmul(tau_bar, self.e_inv_t, out=taus)
        t2 = perf()
        cost["model_s"] += mt[0]
        cost["controller_s"] += (t2 - t1) - mt[0]
        return slide, team.eta_r_prev                 # a new array every step (never written again)


def _record(rec: Recording, sc: MobileScenario, law, out, taus, slide, eta_ref, th, theta_true) -> None:
    """One decimated sample of the run (after the step: the simulator's state at ``out.t_s``)."""
    rec.t.append(out.t_s)
    rec.q.append(out.q.copy())
    rec.eta.append(out.eta.copy())
    rec.ee.append(out.ee_pos_m.copy())
    pos1, vel1, _ = thesis_trajectory(out.t_s, sc.traj_start_m, sc.traj_z_m)
    rec.ee_d.append(law.ee_desired(pos1))
    rec.base_d.append(pos1[0:2] + sc.platform_offsets_m)
    rec.base_vel_d.append(vel1[0:2])
    rec.obj.append(out.object_pose.copy())
    rec.obj_d.append(pos1 + sc.ee_offsets_m.mean(axis=0))
    rec.grasp_force.append(out.grasp_force_n.copy())
    rec.internal.append(out.internal_force_n.copy())
    rec.tau.append(taus.copy())
    rec.sliding.append(slide)
    rec.eta_ref.append(eta_ref)
    rec.theta_err.append(np.linalg.norm(th - theta_true, axis=1) / np.linalg.norm(theta_true))
    rec.theta_norm.append(np.linalg.norm(th, axis=1))


def simulate(sc: MobileScenario, *, progress: bool = True) -> RunResult:
    """Run the closed loop of a validated scenario.

    Each period: read every robot's sensors, evaluate the controller's model
    (Jacobians, regressor), compute every agent's torque (chapter 6: first all
    sliding vectors, which are then pushed to the delayed graph, then the
    torques; :class:`_Chapter5`, :class:`_Chapter6`), and step the constrained
    simulator. Wall time is split into model evaluation, control law and
    simulator step (constraint solve).
    """
    from hapbridge.sim_devices.mobile import MobileSim, ObjectSetup, RobotSetup

    n = sc.n_robots
    dt = sc.dt_s
    sim = MobileSim([RobotSetup(sc.params, q) for q in sc.q0],
                    ObjectSetup(sc.object_mass_kg, sc.object_inertia_kgm2, sc.object_pose0),
                    dt_s=dt, substeps=sc.substeps, drift_beta=sc.drift_beta,
                    baumgarte_omega_rps=sc.baumgarte_omega_rps)
    model = MobileManipulatorModel(sc.params)            # kinematics/regressor (geometry is known)
    theta_true = model.parameters()
    e_inv = np.linalg.inv(model.E_bar())
    wrong_models = [MobileManipulatorModel(_wrong_estimate(sc.params, s)) for s in sc.estimate_scale]
    # the box is centred on the true values only to size it; its width (bound_rel) is
    # what matters: estimates start far from the truth and are never told it.
    box = parameter_box(theta_true, rel=sc.bound_rel)
    law = (_Chapter5 if sc.chapter == 5 else _Chapter6)(sc, model, wrong_models, box, e_inv)
    steps = int(round(sc.duration_s / dt))
    rec_every = max(1, int(round(1.0 / (sc.record_hz * dt))))
    rec = Recording()
    cost = {"model_s": 0.0, "controller_s": 0.0, "constraint_solve_s": 0.0}
    viol_max = nonhol_max = 0.0
    nonfinite = 0
    slide_max = [0.0] * n                            # per robot, Python floats (cheaper per step)
    theta_norm_max = np.linalg.norm(law.estimates(), axis=1)
    taus = np.zeros((n, 4))
    bar = Progress(f"mobile ch{sc.chapter} {sc.controller}", steps) if progress else None
    stopped = None
    perf = time.perf_counter
    total = np.add.reduce                             # a.sum() without its Python wrapper (axis=None)
    wall0 = perf()
    for k in range(steps):
        t = k * dt
        pos, vel, acc = thesis_trajectory(t, sc.traj_start_m, sc.traj_z_m)
        try:
            slide, eta_ref = law.step(k, sim, pos, vel, acc, taus, cost, perf)
        except np.linalg.LinAlgError as exc:
            stopped = f"controller failed at t = {t:.3f} s: {exc}"
            nonfinite += 1
            break
        if not math.isfinite(total(taus, axis=None)):             # a sum is finite only if every entry is
            nonfinite += int(np.sum(~np.isfinite(taus)))
            taus = np.where(np.isfinite(taus), taus, 0.0)  # safe state: no torque where the law failed
        s0 = perf()
        try:
            out = sim.step(taus)
        except (DeviceCommandError, np.linalg.LinAlgError, FloatingPointError) as exc:
            stopped = f"simulator refused to step at t = {t:.3f} s: {exc}"
            nonfinite += 1
            break
        cost["constraint_solve_s"] += perf() - s0
        if not (math.isfinite(total(out.q, axis=None)) and math.isfinite(total(out.eta, axis=None))) and not (
                np.all(np.isfinite(out.q)) and np.all(np.isfinite(out.eta))):   # (the sums could overflow)
            nonfinite += int(np.sum(~np.isfinite(out.q)) + np.sum(~np.isfinite(out.eta)))
            stopped = f"state became non-finite at t = {t:.3f} s"
            break
        viol_max = max(viol_max, out.grasp_drift_max_m)
        nonhol_max = max(nonhol_max, max(map(abs, out.nonholonomic_violation_mps.tolist())))
        if t >= sc.sliding_transient_s:
            slide_max = [max(m, math.hypot(*row)) for m, row in zip(slide_max, slide.tolist())]
        if k % rec_every == 0:  # estimates are checked at the recording rate (they move slowly)
            th = law.estimates()
            theta_norm_max = np.maximum(theta_norm_max, np.linalg.norm(th, axis=1))
            _record(rec, sc, law, out, taus, slide, eta_ref, th, theta_true)
        if bar is not None:
            bar.update(k + 1)
    wall = perf() - wall0
    if bar is not None:
        bar.close()
    return RunResult(rec=rec.arrays(), steps=(k + 1) if steps else 0, wall_s=wall, cost_s=cost,
                     constraint_violation_max=viol_max, nonholonomic_violation_max=nonhol_max,
                     nonfinite_values=nonfinite, sliding_max_after=np.array(slide_max), theta_norm_max=theta_norm_max,
                     stopped_early=stopped)


# --- summary -------------------------------------------------------------------


def _rms(x: np.ndarray, axis=0) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=axis)) if x.size else np.full(x.shape[1:], np.nan)


def summarize(sc: MobileScenario, res: RunResult) -> dict:
    """The summary document (its keys are a contract: tools read them; per robot where it says so).

    RMS values are taken after ``run.transient_s`` (10 s by default), the
    sliding-vector maximum after ``run.sliding_transient_s`` (5 s); if the run
    is shorter, over its second half.
    """
    r = res.rec
    t = r["t"]
    n = sc.n_robots
    if t.size == 0:
        return {"nonfinite_values": res.nonfinite_values or 1, "stopped_early": res.stopped_early}
    after = t >= sc.transient_s
    if not after.any():
        after = t >= t[-1] / 2
    ee_err = np.linalg.norm(r["ee"] - r["ee_d"], axis=2)               # (K, N)
    base_err = np.linalg.norm(r["q"][:, :, 0:2] - r["base_d"], axis=2)  # (K, N)
    obj_err = np.linalg.norm(r["obj"][:, 0:3] - r["obj_d"], axis=1)     # (K,)
    fint = np.linalg.norm(r["internal"], axis=1)                        # (K,)
    # formation: relative positions of the platforms against their offsets
    rel_err = []
    for i in range(n):
        for j in range(i + 1, n):
            d = (r["q"][:, i, 0:2] - r["q"][:, j, 0:2]) - (sc.platform_offsets_m[i] - sc.platform_offsets_m[j])
            rel_err.append(np.linalg.norm(d, axis=1))
    rel_err = np.array(rel_err).T
    # platform velocity disagreement (velocity consensus, Theorem 2), mean over the last second
    th = r["q"][:, :, 2]
    vp = r["eta"][:, :, 0:1] * np.stack((np.cos(th), np.sin(th)), axis=2)  # (K, N, 2)
    last = t >= t[-1] - 1.0
    vp_dis = max(float(np.mean(np.linalg.norm(vp[last, i] - vp[last, j], axis=1)))
                 for i in range(n) for j in range(i + 1, n))
    base_vel_err = np.linalg.norm(vp - r["base_vel_d"][:, None, :], axis=2)  # (K, N), vs the common desired velocity
    sim_time = res.steps * sc.dt_s
    steps = max(res.steps, 1)
    summary = {
        "scenario": sc.title,
        "chapter": sc.chapter,
        "controller": sc.controller,
        "duration_s": float(t[-1]),
        "dt_s": sc.dt_s,
        "n_robots": n,
        "ee_error_rms_m": _rms(ee_err[after]).tolist(),
        "ee_error_final_m": ee_err[-1].tolist(),
        "ee_error_max_after_transient_m": ee_err[after].max(axis=0).tolist(),
        "platform_error_final_m": base_err[-1].tolist(),
        "platform_error_max_m": base_err.max(axis=0).tolist(),
        "platform_formation_error_final_m": float(rel_err[-1].max()),
        "platform_velocity_disagreement_mps": vp_dis,
        "base_velocity_error_rms_mps": _rms(base_vel_err[after]).tolist(),
        "ee_error_at_snapshots_m": {f"{ts:g}": ee_err[int(np.argmin(np.abs(t - ts)))].tolist()
                                    for ts in sc.snapshot_times_s if ts <= t[-1]},
        "sliding_vector_max": res.sliding_max_after.tolist() if sc.chapter == 6 else None,
        "velocity_error_max_after_5s": res.sliding_max_after.tolist() if sc.chapter == 5 else None,
        "object_error_rms_m": float(_rms(obj_err[after])),
        "object_error_final_m": float(obj_err[-1]),
        "object_travel_m": float(np.linalg.norm(r["obj"][-1, 0:2] - r["obj"][0, 0:2])),
        "internal_force_rms_n": float(_rms(fint[after])),
        "internal_force_max_n": float(fint.max()),
        "constraint_violation_max": res.constraint_violation_max,
        "nonholonomic_violation_max": res.nonholonomic_violation_max,
        "parameter_error_rel_final": r["theta_err"][-1].tolist(),
        "parameter_norm_max": res.theta_norm_max.tolist(),
        "realtime_factor": sim_time / res.wall_s if res.wall_s > 0 else None,
        "cost_per_step_us": {k[:-2] + "_us": 1e6 * v / steps for k, v in res.cost_s.items()},
        "nonfinite_values": res.nonfinite_values,
        "stopped_early": res.stopped_early,
        "rms_after_s": float(t[after][0]),
    }
    if sc.graph is not None:
        summary["graph_delay_s"] = sc.graph.max_delay_s()
    return summary


# --- figures and recording -------------------------------------------------------


def _figures(sc: MobileScenario, res: RunResult, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = res.rec
    t = r["t"]
    n = sc.n_robots
    names = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=90)
        plt.close(fig)
        names.append(name)

    (_figures_ch5 if sc.chapter == 5 else _figures_ch6)(plt, r, t, n, sc, save)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i in range(n):
        ax.plot(t, r["theta_err"][:, i], label=f"robot {i}")
    ax.set_title("parameter estimate |theta_hat - theta| / |theta|")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=7)
    save(fig, "parameter_estimates.png")
    return names




AXES = ("x", "y", "z")


def _figures_ch5(plt, r: dict, t: np.ndarray, n: int, sc: MobileScenario, save) -> None:
    """Figures 5.2-5.5: end-effectors, base velocities, joints, object, internal force, velocities."""
    axes_lbl = AXES
    fig, ax = plt.subplots(2, n, figsize=(10, 6), squeeze=False)
    for i in range(n):
        for c in range(3):
            ax[0, i].plot(t, r["ee"][:, i, c], label=f"{axes_lbl[c]}_EE")
            ax[0, i].plot(t, r["ee_d"][:, i, c], "--", label=f"{axes_lbl[c]}_EE,d")
            ax[1, i].plot(t, r["ee_d"][:, i, c] - r["ee"][:, i, c], label=f"e_{axes_lbl[c]}")
        ax[0, i].set_title(f"robot {i}: end-effector (m)")
        ax[1, i].set_title(f"robot {i}: end-effector error (m)")
        ax[0, i].legend(fontsize=7)
        ax[1, i].legend(fontsize=7)
        ax[1, i].set_xlabel("t (s)")
    save(fig, "fig5_2_ee_positions_errors.png")
    fig, ax = plt.subplots(2, n, figsize=(10, 6), squeeze=False)
    for i in range(n):
        th = r["q"][:, i, 2]
        v = r["eta"][:, i, 0]
        for c, (lbl, f) in enumerate((("x_dot", np.cos), ("y_dot", np.sin))):
            ax[c, i].plot(t, v * f(th), label=lbl)
            ax[c, i].plot(t, r["base_vel_d"][:, c], "--", label=lbl + ",d")
            ax[c, i].set_title(f"robot {i}: base {lbl} (m/s)")
            ax[c, i].legend(fontsize=7)
        ax[1, i].set_xlabel("t (s)")
    save(fig, "fig5_3_base_velocities.png")
    fig, ax = plt.subplots(2, 2, figsize=(10, 6))
    for i in range(n):
        ax[0, i].plot(t, r["q"][:, i, 3], label="theta_1")
        ax[0, i].plot(t, r["q"][:, i, 4], label="theta_2")
        ax[0, i].set_title(f"robot {i}: joint angles (rad)")
        ax[0, i].legend(fontsize=7)
    ax[1, 0].plot(r["obj"][:, 0], r["obj"][:, 1], label="object")
    ax[1, 0].plot(r["obj_d"][:, 0], r["obj_d"][:, 1], "--", label="desired")
    ax[1, 0].set_title("object path (m)")
    ax[1, 0].set_aspect("equal", adjustable="datalim")
    ax[1, 0].legend(fontsize=7)
    ax[1, 1].plot(t, np.linalg.norm(r["internal"], axis=1))
    ax[1, 1].set_title("internal force |(I - G+G) h| (N)")
    ax[1, 1].set_xlabel("t (s)")
    save(fig, "fig5_4_joints_object_internal_force.png")
    fig, ax = plt.subplots(3, n, figsize=(10, 8), squeeze=False)
    lbl = ("v", "omega", "th1_dot", "th2_dot")
    for i in range(n):
        for c in range(4):
            ax[0, i].plot(t, r["eta"][:, i, c], label=lbl[c])
            ax[1, i].plot(t, r["eta_ref"][:, i, c], label=lbl[c] + ",c")
            ax[2, i].plot(t, r["sliding"][:, i, c], label="e_" + lbl[c])
        ax[0, i].set_title(f"robot {i}: eta")
        ax[1, i].set_title(f"robot {i}: eta_c")
        ax[2, i].set_title(f"robot {i}: eta - eta_c")
        for a in ax[:, i]:
            a.legend(fontsize=6)
        ax[2, i].set_xlabel("t (s)")
    save(fig, "fig5_5_velocities.png")


def _figures_ch6(plt, r: dict, t: np.ndarray, n: int, sc: MobileScenario, save) -> None:
    """Figures 6.5-6.14: end-effector errors and torques, platforms and sliding vectors, the
    object's error, the formation at the snapshot times."""
    axes_lbl = AXES
    tag = "6_5" if sc.graph.max_delay_s() <= 0.5 else "6_10"
    fig, ax = plt.subplots(n, 2, figsize=(10, 2.6 * n), squeeze=False)
    for i in range(n):
        for c in range(3):
            ax[i, 0].plot(t, r["ee"][:, i, c] - r["ee_d"][:, i, c], label=f"e_{axes_lbl[c]}")
        for c, l in enumerate(("tau_R", "tau_L", "tau_1", "tau_2")):
            ax[i, 1].plot(t, r["tau"][:, i, c], label=l)
        ax[i, 0].set_title(f"agent {i}: end-effector error (m)")
        ax[i, 1].set_title(f"agent {i}: actuator torques (N m)")
        ax[i, 0].legend(fontsize=7)
        ax[i, 1].legend(fontsize=7)
    save(fig, f"fig{tag}_ee_errors_torques.png")
    tag2 = "6_6" if tag == "6_5" else "6_11"
    fig, ax = plt.subplots(n, 2, figsize=(10, 2.6 * n), squeeze=False)
    for i in range(n):
        for c in range(2):
            ax[i, 0].plot(t, r["q"][:, i, c] - r["base_d"][:, i, c], label=f"e_p{axes_lbl[c]}")
        for c in range(3):
            ax[i, 1].plot(t, r["sliding"][:, i, c], label=f"e_x,{axes_lbl[c]}")
        ax[i, 0].set_title(f"agent {i}: platform position error (m)")
        ax[i, 1].set_title(f"agent {i}: sliding vector e_x (m/s)")
        ax[i, 0].legend(fontsize=7)
        ax[i, 1].legend(fontsize=7)
    save(fig, f"fig{tag2}_platform_sliding.png")
    tag3 = "6_7" if tag == "6_5" else "6_12"
    fig, ax = plt.subplots(2, 2, figsize=(10, 6))
    first = t <= 5.0
    for i in range(min(n, 3)):
        a = ax.flat[i]
        for c in range(3):
            a.plot(t[first], r["sliding"][first, i, c], label=f"e_x,{axes_lbl[c]}")
        a.set_title(f"agent {i}: sliding vector, first 5 s (m/s)")
        a.legend(fontsize=7)
    a = ax.flat[3]
    for c in range(3):
        a.plot(t, r["obj"][:, c] - r["obj_d"][:, c], label=f"e_o,{axes_lbl[c]}")
    a.set_title("object tracking error (m)")
    a.legend(fontsize=7)
    save(fig, f"fig{tag3}_sliding_object.png")
    tag4 = ("6_8", "6_9") if tag == "6_5" else ("6_13", "6_14")
    for ts, tg in zip(sc.snapshot_times_s[:2], tag4):
        if ts > t[-1]:
            continue
        kk = int(np.argmin(np.abs(t - ts)))
        fig, a = plt.subplots(figsize=(5, 5))
        ee = r["ee"][kk]
        a.fill(ee[:, 0], ee[:, 1], alpha=0.3, label="object (grasp polygon)")
        a.plot(ee[:, 0], ee[:, 1], "o", label="end-effectors")
        a.plot(r["ee_d"][kk][:, 0], r["ee_d"][kk][:, 1], "x", label="desired")
        a.plot(r["q"][kk, :, 0], r["q"][kk, :, 1], "s", label="platforms")
        for i in range(n):
            a.plot([r["q"][kk, i, 0], ee[i, 0]], [r["q"][kk, i, 1], ee[i, 1]], "k-", lw=0.8)
            a.annotate(str(i), ee[i, 0:2])
        a.set_aspect("equal", adjustable="datalim")
        a.set_title(f"end-effector positions (m) at {t[kk]:.1f} s")
        a.legend(fontsize=7)
        save(fig, f"fig{tg}_formation_{ts:g}s.png")


def _quat_z(yaw: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) of rotations about z, shape (..., 4)."""
    h = 0.5 * np.asarray(yaw)
    return np.stack((np.zeros_like(h), np.zeros_like(h), np.sin(h), np.cos(h)), axis=-1)


def _save_rrd(sc: MobileScenario, res: RunResult, path: Path) -> None:
    """Scalars (batched with send_columns) and a decimated 3-D scene, after the run."""
    import rerun as rr

    from hapbridge.offline.recording import open_rrd, send_series, set_time

    r = res.rec
    t = r["t"]
    n = sc.n_robots
    rec = open_rrd(path, f"hapbridge-mobile-ch{sc.chapter}", rrd_blueprint(n))
    series = {}
    ee_err = np.linalg.norm(r["ee"] - r["ee_d"], axis=2)
    for i in range(n):
        series[f"errors/ee/robot{i}"] = ee_err[:, i]
        series[f"errors/platform/robot{i}"] = np.linalg.norm(r["q"][:, i, 0:2] - r["base_d"][:, i], axis=1)
        series[f"sliding/robot{i}"] = np.linalg.norm(r["sliding"][:, i], axis=1)
        series[f"parameters/rel_error/robot{i}"] = r["theta_err"][:, i]
        for c in range(4):
            series[f"torque/robot{i}/{c}"] = r["tau"][:, i, c]
    series["errors/object"] = np.linalg.norm(r["obj"][:, 0:3] - r["obj_d"], axis=1)
    series["force/internal"] = np.linalg.norm(r["internal"], axis=1)
    send_series(rec, t, series)
    # 3-D scene at rrd_hz
    l1 = sc.params.link1_length_m
    every = max(1, int(round((1.0 / sc.rrd_hz) / (t[1] - t[0])))) if t.size > 1 else 1
    path_d = r["obj_d"]
    rec.log("world/desired_object_path", rr.LineStrips3D([path_d]), static=True)
    colors = [(230, 80, 60), (60, 160, 230), (90, 200, 90), (200, 160, 40), (160, 90, 200)]
    for k in range(0, t.size, every):
        set_time(rec, t[k], k)
        q = r["q"][k]
        base = np.column_stack((q[:, 0], q[:, 1], np.full(n, 0.15)))
        rec.log("world/bases", rr.Boxes3D(centers=base, half_sizes=[[0.4, 0.3, 0.15]] * n,
                                          quaternions=_quat_z(q[:, 2]),
                                          colors=[colors[i % len(colors)] for i in range(n)]))
        strips = []
        for i in range(n):
            j2 = np.array([q[i, 0], q[i, 1], l1])
            strips.append(np.vstack(([q[i, 0], q[i, 1], 0.3], j2, r["ee"][k, i])))
        rec.log("world/arms", rr.LineStrips3D(strips, radii=0.03))
        ee = r["ee"][k]
        rec.log("world/object", rr.LineStrips3D([np.vstack((ee, ee[:1]))], radii=0.05, colors=[(240, 200, 40)]))
        rec.log("world/object/centre", rr.Points3D([r["obj"][k, 0:3]], radii=0.06))
        rec.log("world/grasp_forces", rr.Arrows3D(origins=ee, vectors=r["grasp_force"][k] * 0.01))
    rec.flush()
    rec.disconnect()


def rrd_blueprint(n_robots: int):
    """The layout of ``run.rrd``: the 3-D scene beside the errors, the internal force, the
    sliding variables, the parameter errors and the torques (``t`` timeline, ``step`` beside it)."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="robots and object"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/errors", name="tracking errors (m)"),
                rrb.TimeSeriesView(origin="/force", name="internal force (N)"),
                rrb.TimeSeriesView(origin="/sliding", name="sliding variables"),
                rrb.TimeSeriesView(origin="/parameters", name="parameter estimates: relative error"),
            ),
            rrb.Vertical(*(rrb.TimeSeriesView(origin=f"/torque/robot{i}", name=f"robot {i} torques")
                           for i in range(n_robots))),
        ),
        rrb.TimePanel(timeline="t"), collapse_panels=True)


def run_scenario(data: dict, *, source=None, out_dir, overrides=None) -> dict:
    """Validate, simulate, summarise and write the outputs of one mobile scenario.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : path, optional
        Where it came from (recorded in the summary).
    out_dir : path
        Output folder (created).
    overrides : dict
        ``duration_s``, ``controller``, ``figures`` (bool), ``rrd`` (bool).

    Returns
    -------
    dict
        The summary (also written to ``out_dir/summary.json``).
    """
    overrides = overrides or {}
    sc = parse_scenario(data, overrides)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = simulate(sc, progress=True)
    summary = summarize(sc, res)
    summary["source"] = str(source) if source is not None else None
    files = []
    if overrides.get("figures", True) and res.rec["t"].size > 1:
        files += _figures(sc, res, out_dir)
    if overrides.get("rrd", True) and res.rec["t"].size > 1:
        _save_rrd(sc, res, out_dir / "run.rrd")
        files.append("run.rrd")
    summary["files"] = files
    write_json(out_dir / "summary.json", summary)
    return summary
