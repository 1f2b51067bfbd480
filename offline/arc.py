"""Runner for ``kind = "arc"`` scenarios: adaptive robust control of one master and
N mobile-manipulator slaves with environment estimation (thesis chapter 7).

``hapbridge sim scenarios/ch7_smms.toml --out out/ch7`` builds

- the master site: the master device from the registry (``[master]``, the
  2-DOF ``master-arm`` double on a fake clock), the target impedance (7.40)
  and the master ARC law (7.42)-(7.46), the force predictor (7.39);
- the link: the master position forward and ``theta_e_hat`` (and, for
  monitoring, the measured ``F_e``) backward, each through its delay profile
  (``[delay.forward]``, ``[delay.backward]``, :mod:`hapbridge.bridge.delay`);
- the slave site: the constrained simulator of N table-6.1 robots holding one
  object against the environment (7.4), and :class:`~hapbridge.control.arc.team.SlaveTeamARC`;

runs them at ``run.dt_s`` and writes ``summary.json`` (the contract keys of
issue 9 and more), PNG figures mirroring figures 7.2-7.8 and ``run.rrd``
(a blueprint, the scalar series and the 3-D scene). ``--controller
force-feedback`` runs the baseline: the master's target is driven by the
delayed **measured** force instead of the predicted one; it is expected to go
unstable, and the run then stops cleanly and reports ``failed_at_s`` /
``failure``.

Example::

    hapbridge sim scenarios/ch7_smms.toml --out out/ch7 --duration 20
    hapbridge sim scenarios/ch7_smms.toml --out out/ch7_ff --controller force-feedback

Every key is validated (docs/arc.md, the shipped scenarios comment each);
unknown keys and wrong values are :class:`~hapbridge.errors.ConfigError`
(the CLI exits 2). Numbering: ports, robots and axes are numbered from 0 in
every output.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.bridge.delay import DelayProfile, profile_from_table
from hapbridge.control.arc.estimator import THETA_E_NAMES, EnvironmentEstimator, environment_force, predict_force
from hapbridge.control.arc.master import MasterARC, PlanarArm, TargetImpedance
from hapbridge.control.arc.slave import ACCELERATION_FEEDFORWARD, ObjectARC, ObjectReference
from hapbridge.control.arc.team import AXES, HoldGains, SlaveTeamARC
from hapbridge.control.cooperative import check_grasp
from hapbridge.control.graph import DelayedSignals, Graph, graph_from_laplacian, make_graph
from hapbridge.drivers import registry
from hapbridge.errors import ConfigError, DeviceCommandError, DeviceError
from hapbridge.models.mobile import MobileManipulatorParams
from hapbridge.offline.mobile import parse_model, robot_tables
from hapbridge.offline.progress import Progress
from hapbridge.outputs import write_json
from hapbridge.validate import Table, check_number, overridden_choice

MODES = ("arc", "force-feedback")
"""``arc``: parameter transmission and force prediction (chapter 7); ``force-feedback``:
the baseline with the delayed measured force fed to the master's target."""
LITERAL_TARGET = {"mass_kg": [2.0, 2.0], "damping_ns_per_m": [0.0, 0.0], "gravity_n": [0.0, 2.0 * 9.8]}
"""Section 7.3's printed target impedance: M_d = diag(2, 2), C_d = 0, G_d = [0, 2 * 9.8]."""


# --- configuration -----------------------------------------------------------


@dataclass
class Bounds:
    """What ``bounded`` means; crossing one ends the run with a ``failure`` (all from the home / rest point)."""

    master_position_max_m: float = 0.05
    object_error_max_m: float = 0.3
    force_max_n: float = 2000.0
    grasp_drift_max_m: float = 0.005


@dataclass
class ArcScenario:
    """A validated chapter-7 scenario (SI units). ``controller`` holds the ``[controller]`` table's
    parameters in the names a site config's ``[controller]`` uses (issue 10)."""

    title: str
    mode: str
    duration_s: float
    dt_s: float
    record_hz: float
    rrd_hz: float
    transient_s: float
    pe_window_s: float
    lag_search_s: float
    substeps: int
    drift_beta: float
    bounds: Bounds
    delay_forward: DelayProfile
    delay_backward: DelayProfile
    k_m: float
    k_f: float
    target: dict
    master: dict
    estimator: dict
    slave: dict
    bases: dict
    master_device: dict
    params: MobileManipulatorParams
    q0: np.ndarray
    object_mass_kg: float
    object_inertia_kgm2: float
    object_pose0: np.ndarray
    grasp_points_m: np.ndarray
    task_axes: list
    environment: dict
    graph: Graph
    base_dir: Path | None = None

    @property
    def n_robots(self) -> int:
        return int(self.q0.shape[0])

    def theta_e_true(self) -> list[float]:
        e = self.environment
        return [*e["damping_ns_per_m"], *e["stiffness_n_per_m"], *e["offset_n"]]


def _choice(t: Table, name: str, default: str, choices) -> str:
    return t.string(name, default, choices=list(choices))


def _target(ct: Table) -> dict:
    tt = ct.table("target", required=False)
    literal = tt.boolean("literal", False)
    if literal:
        for k in ("damping_ns_per_m", "gravity_n", "mass_kg"):
            if tt.has(k):
                raise ConfigError(tt.key(k), tt.raw(k), "cannot be combined with literal = true (the printed values)")
        tt.reject_unknown()
        return {"literal": True, **LITERAL_TARGET}
    out = {"literal": False, "mass_kg": tt.vector("mass_kg", 2, [2.0, 2.0], positive=True),
           "damping_ns_per_m": tt.vector("damping_ns_per_m", 2, [10.0, 50.0]),
           "gravity_n": tt.vector("gravity_n", 2, [0.0, 0.0])}
    tt.reject_unknown()
    return out


def _box(t: Table, stem: str, unit: str, initial, lo, hi) -> tuple[list, list, list]:
    """``<stem>_initial_<unit>``, ``<stem>_min_<unit>``, ``<stem>_max_<unit>`` (2 numbers each), checked."""
    i = t.vector(f"{stem}_initial_{unit}", 2, initial)
    a = t.vector(f"{stem}_min_{unit}", 2, lo)
    b = t.vector(f"{stem}_max_{unit}", 2, hi)
    for k in range(2):
        if a[k] > b[k]:
            raise ConfigError(t.key(f"{stem}_min_{unit}"), a, f"entry {k} exceeds {stem}_max_{unit} = {b}")
        if not a[k] <= i[k] <= b[k]:
            raise ConfigError(t.key(f"{stem}_initial_{unit}"), i, f"entry {k} is outside [{a[k]}, {b[k]}]")
    return i, a, b


def _master(ct: Table) -> dict:
    mt = ct.table("master", required=False)
    m_i, m_lo, m_hi = _box(mt, "mass", "kg", [0.5, 0.5], [0.1, 0.1], [5.0, 5.0])
    i_i, i_lo, i_hi = _box(mt, "inertia", "kgm2", [0.1, 0.1], [0.01, 0.01], [1.0, 1.0])
    out = {
        "link_lengths_m": mt.vector("link_lengths_m", 2, [0.1, 0.1], positive=True),
        "link_coms_m": mt.vector("link_coms_m", 2, [0.05, 0.05], nonneg=True),
        "gravity_mps2": mt.number("gravity_mps2", 9.8, nonneg=True),
        "home_q_rad": mt.vector("home_q_rad", 2, [0.0, math.pi / 2]),
        "k_m1_per_s": mt.vector("k_m1_per_s", 2, [150.0, 150.0], positive=True),
        "k_p_ns_per_m": mt.vector("k_p_ns_per_m", 2, [75.0, 37.5], positive=True),
        "adaptation_gain": mt.vector("adaptation_gain", 4, [2.0, 2.0, 4.0, 4.0], nonneg=True),
        "theta_initial": [*m_i, *i_i], "theta_min": [*m_lo, *i_lo], "theta_max": [*m_hi, *i_hi],
        "robust_sigma_w": mt.number("robust_sigma_w", 20.0, positive=True),
        "robust_gain_max_ns_per_m": mt.number("robust_gain_max_ns_per_m", 100.0, nonneg=True),
        "sign": _choice(mt, "sign", "corrected", ("corrected", "printed")),
    }
    mt.reject_unknown()
    return out


def _estimator(ct: Table) -> dict:
    et = ct.table("estimator", required=False)
    b = _box(et, "damping", "ns_per_m", [80.0, 0.0], [0.0, -40.0], [100.0, 100.0])
    k = _box(et, "stiffness", "n_per_m", [80.0, 3.0], [0.0, 0.0], [80.0, 80.0])
    c = _box(et, "offset", "n", [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    out = {
        "filter_time_constant_s": et.number("filter_time_constant_s", 0.005, positive=True),
        "forgetting_per_s": et.number("forgetting_per_s", 0.02, nonneg=True),
        "covariance_bound": et.number("covariance_bound", 5000.0, positive=True),
        "normalisation": et.number("normalisation", 0.1, nonneg=True),
        "covariance_initial": et.number("covariance_initial", 5000.0, positive=True),
        "covariance_initial_fixed": et.number("covariance_initial_fixed", 0.0, nonneg=True),
        "theta_initial": [*b[0], *k[0], *c[0]], "theta_min": [*b[1], *k[1], *c[1]],
        "theta_max": [*b[2], *k[2], *c[2]],
        "sign": _choice(et, "sign", "corrected", ("corrected", "printed")),
        "covariance_rule": _choice(et, "covariance_rule", "corrected", ("corrected", "printed")),
        "projection": _choice(et, "projection", "gamma", ("gamma", "componentwise")),
    }
    et.reject_unknown()
    return out


def _slave(ct: Table, n: int) -> dict:
    st = ct.table("slave", required=False)
    m_i, m_lo, m_hi = _box(st, "mass", "kg", [5.0, 5.0], [1.0, 1.0], [100.0, 100.0])
    g_i, g_lo, g_hi = _box(st, "gravity", "n", [0.0, 49.0], [-50.0, 0.0], [50.0, 300.0])
    out = {
        "filter_time_constant_s": st.number("filter_time_constant_s", 0.005, positive=True),
        "acceleration_feedforward": _choice(st, "acceleration_feedforward", "step-mean", ACCELERATION_FEEDFORWARD),
        "k_s1_per_s": st.vector("k_s1_per_s", 2, [50.0, 150.0], positive=True),
        "k_d_ns_per_m": st.vector("k_d_ns_per_m", 2, [250.0, 375.0], positive=True),
        "adaptation_gain": st.vector("adaptation_gain", 4, [20.0, 20.0, 200.0, 200.0], nonneg=True),
        "theta_initial": [*m_i, *g_i], "theta_min": [*m_lo, *g_lo], "theta_max": [*m_hi, *g_hi],
        "robust_sigma_w": st.number("robust_sigma_w", 100.0, positive=True),
        "robust_gain_max_ns_per_m": st.number("robust_gain_max_ns_per_m", 250.0, nonneg=True),
        "hold": HoldGains(st.number("hold_stiffness_n_per_m", 2000.0, nonneg=True),
                          st.number("hold_damping_ns_per_m", 400.0, nonneg=True),
                          st.number("hold_yaw_stiffness_nm_per_rad", 400.0, nonneg=True),
                          st.number("hold_yaw_damping_nms_per_rad", 80.0, nonneg=True)),
        "distribution_weights": st.vector("distribution_weights", n, [1.0] * n, positive=True),
        "squeeze_force_n": st.number("squeeze_force_n", 0.0),
    }
    st.reject_unknown()
    return out


def _bases(ct: Table, n: int) -> dict:
    bt = ct.table("bases", required=False)
    out = {
        "k_pv_per_s": bt.number("k_pv_per_s", 10.0, nonneg=True),
        "k_bp_per_s": bt.number("k_bp_per_s", 14.0, nonneg=True),
        "consensus_gain": bt.number("consensus_gain", 1.0, nonneg=True),
        "inertia_estimate_scale": bt.vector("inertia_estimate_scale", n, [1.0] * n, positive=True),
        "m_hat_period_s": bt.number("m_hat_period_s", 0.01, positive=True),
    }
    bt.reject_unknown()
    return out


def _graph(root: Table, n: int) -> Graph:
    gt = root.table("graph")
    delay = gt.number("delay_s", nonneg=True)
    if gt.has("laplacian") == gt.has("weights"):
        raise ConfigError("graph", sorted(gt.data), "give exactly one of 'laplacian' or 'weights'")
    if gt.has("laplacian"):
        g = graph_from_laplacian(gt.matrix("laplacian", n, n, what="N x N Laplacian, L = D - W"), delay_s=delay,
                                 key="graph")
    else:
        g = make_graph(gt.matrix("weights", n, n, what="N x N adjacency"), delay_s=delay, key="graph")
    if gt.has("in_degree"):
        g = make_graph(g.weights, delay_s=delay, in_degree=gt.raw("in_degree"), key="graph")
    gt.reject_unknown()
    return g


def parse_scenario(data: dict, overrides: dict | None = None, *, base_dir: Path | None = None) -> ArcScenario:
    """Validate a ``kind = "arc"`` scenario; apply the CLI overrides (``duration_s``, ``controller``).

    Raises
    ------
    ConfigError
        Naming the dotted key, the value and the rule.
    """
    overrides = overrides or {}
    root = Table(data)
    root.string("kind", choices=["arc"])
    root.integer("version", minimum=1, maximum=1)
    title = root.string("title", "")

    run = root.table("run")
    duration = run.number("duration_s", positive=True)
    if overrides.get("duration_s") is not None:
        duration = check_number("--duration", overrides["duration_s"], positive=True)
    dt = run.number("dt_s", 1e-3, positive=True, le=0.005)
    record_hz = run.number("record_hz", 100.0, positive=True)
    rrd_hz = run.number("rrd_hz", 25.0, positive=True)
    transient = run.number("transient_s", 10.0, nonneg=True)
    pe_window = run.number("pe_window_s", 2.0, positive=True)
    lag_search = run.number("lag_search_s", 2.5, positive=True)
    substeps = run.integer("substeps", 1, minimum=1, maximum=20)
    drift_beta = run.number("drift_beta", 0.3, nonneg=True, le=1.0)
    bt = run.table("bounds", required=False)
    bounds = Bounds(bt.number("master_position_max_m", 0.05, positive=True),
                    bt.number("object_error_max_m", 0.3, positive=True),
                    bt.number("force_max_n", 2000.0, positive=True),
                    bt.number("grasp_drift_max_m", 0.005, positive=True))
    bt.reject_unknown()
    run.reject_unknown()

    dly = root.table("delay")
    forward = profile_from_table(dly.table("forward"), base_dir=base_dir)
    backward = profile_from_table(dly.table("backward"), base_dir=base_dir)
    dly.reject_unknown()

    params = parse_model(root, "6.1")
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
    check_grasp(grasp, key="object.grasp_points_m")
    axes = ot.raw("task_axes", ["x", "z"])
    if not isinstance(axes, list) or len(axes) != 2 or len(set(axes)) != 2 or any(a not in AXES for a in axes) \
            or "z" not in axes:
        raise ConfigError("object.task_axes", axes, 'must be two distinct of "x", "y", "z", including "z"')
    ot.reject_unknown()

    et = root.table("environment")
    env = {"damping_ns_per_m": et.vector("damping_ns_per_m", 2), "stiffness_n_per_m": et.vector("stiffness_n_per_m", 2),
           "offset_n": et.vector("offset_n", 2, [0.0, 0.0])}
    et.reject_unknown()

    graph = _graph(root, n)

    dev = root.table("master")
    dev_type = dev.string("type", "master-arm")
    dev_opts = dev.raw("options", {})
    if not isinstance(dev_opts, dict):
        raise ConfigError("master.options", dev_opts, "must be a table")
    dev.reject_unknown()

    ct = root.table("controller")
    mode = overridden_choice(ct, "mode", "arc", MODES, overrides.get("controller"))
    k_m = ct.number("k_m", 10.0, positive=True)
    k_f = ct.number("k_f", 0.1, nonneg=True)
    target = _target(ct)
    master = _master(ct)
    estimator = _estimator(ct)
    slave = _slave(ct, n)
    bases = _bases(ct, n)
    ct.reject_unknown()
    root.reject_unknown()

    sc = ArcScenario(title=title, mode=mode, duration_s=duration, dt_s=dt, record_hz=record_hz, rrd_hz=rrd_hz,
                     transient_s=transient, pe_window_s=pe_window, lag_search_s=lag_search, substeps=substeps,
                     drift_beta=drift_beta, bounds=bounds, delay_forward=forward, delay_backward=backward, k_m=k_m,
                     k_f=k_f, target=target, master=master, estimator=estimator, slave=slave, bases=bases,
                     master_device={"type": dev_type, "options": dev_opts}, params=params, q0=q0,
                     object_mass_kg=m_o, object_inertia_kgm2=i_o, object_pose0=pose0, grasp_points_m=grasp,
                     task_axes=axes, environment=env, graph=graph, base_dir=base_dir)
    _check_grasp_matches(sc)
    return sc


def _check_grasp_matches(sc: ArcScenario) -> None:
    """The grasp points must sit on the robots' initial end-effectors (1 mm), as the simulator requires."""
    from hapbridge.models.mobile import TeamModel

    ee, _, _ = TeamModel(sc.params, sc.n_robots).kinematics(sc.q0)
    c, s = math.cos(sc.object_pose0[3]), math.sin(sc.object_pose0[3])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    mismatch = np.linalg.norm(sc.object_pose0[:3] + sc.grasp_points_m @ rot.T - ee, axis=1)
    if mismatch.max() > 1e-3:
        i = int(np.argmax(mismatch))
        raise ConfigError(f"robots[{i}].q0", sc.q0[i].tolist(),
                          f"puts end-effector {i} {mismatch[i]:.4g} m from object.grasp_points_m[{i}] (must be within 1 mm)")


# --- building the two sites ------------------------------------------------------


def build_master_site(sc: ArcScenario, clock) -> tuple[Any, TargetImpedance, MasterARC]:
    """The master device (from the registry, on ``clock``), the target (7.40) and the master law (7.44)."""
    opts = dict(sc.master_device["options"])
    op = opts.get("operator")
    if isinstance(op, dict) and isinstance(op.get("file"), str) and sc.base_dir is not None \
            and not Path(op["file"]).is_absolute():
        opts["operator"] = {**op, "file": str(sc.base_dir / op["file"])}   # relative to the scenario's folder
    try:
        dev = registry.create(sc.master_device["type"], opts, clock=clock)
    except ConfigError as exc:
        raise ConfigError(exc.key.replace("device", "master.options", 1), exc.value, exc.rule) from None
    if dev.spec.actuated_dof < 2 or dev.spec.sensed_dof < 2 or not dev.spec.has_force_sensor:
        raise ConfigError("master.type", sc.master_device["type"],
                          "the ARC master needs 2 sensed and actuated axes and a measured operator force")
    t = sc.target
    target = TargetImpedance(t["mass_kg"], t["damping_ns_per_m"], t["gravity_n"], sc.k_f)
    m = sc.master
    arm = PlanarArm(m["link_lengths_m"][0], m["link_lengths_m"][1], m["link_coms_m"][0], m["link_coms_m"][1],
                    m["gravity_mps2"])
    law = MasterARC(arm, m["home_q_rad"], m["theta_initial"], m["theta_min"], m["theta_max"], m["adaptation_gain"],
                    m["k_m1_per_s"], m["k_p_ns_per_m"], m["robust_sigma_w"], m["robust_gain_max_ns_per_m"], m["sign"])
    return dev, target, law


def build_slave_site(sc: ArcScenario):
    """The simulated robots + object + environment, and the slave laws."""
    from hapbridge.sim_devices.mobile import LinearContact, MobileSim, ObjectSetup, RobotSetup

    axes = [AXES[a] for a in sc.task_axes]
    env = sc.environment
    environment = LinearContact(axes, sc.object_pose0[:3], env["damping_ns_per_m"], env["stiffness_n_per_m"],
                                env["offset_n"])
    sim = MobileSim([RobotSetup(sc.params, q) for q in sc.q0],
                    ObjectSetup(sc.object_mass_kg, sc.object_inertia_kgm2, sc.object_pose0, sc.grasp_points_m),
                    environment=environment, dt_s=sc.dt_s, substeps=sc.substeps, drift_beta=sc.drift_beta)
    e, s, b = sc.estimator, sc.slave, sc.bases
    estimator = EnvironmentEstimator(e["theta_initial"], e["theta_min"], e["theta_max"],
                                     covariance0=e["covariance_initial"],
                                     covariance0_fixed=e["covariance_initial_fixed"],
                                     forgetting_per_s=e["forgetting_per_s"],
                                     covariance_bound=e["covariance_bound"], normalisation=e["normalisation"],
                                     filter_time_constant_s=e["filter_time_constant_s"], dt_s=sc.dt_s, sign=e["sign"],
                                     covariance_rule=e["covariance_rule"], projection=e["projection"])
    team = SlaveTeamARC(
        params=sc.params, m_hat_params=[sc.params.with_inertia_scale(x) for x in b["inertia_estimate_scale"]],
        grasp_points_m=sc.grasp_points_m, rest_pose=sc.object_pose0, task_axes=sc.task_axes,
        platform_home_m=sc.q0[:, 0:2],
        reference=ObjectReference(s["filter_time_constant_s"], sc.dt_s, sc.k_m, s["acceleration_feedforward"]),
        estimator=estimator,
        object_arc=ObjectARC(s["k_s1_per_s"], s["k_d_ns_per_m"], s["theta_initial"], s["theta_min"], s["theta_max"],
                             s["adaptation_gain"], s["robust_sigma_w"], s["robust_gain_max_ns_per_m"]),
        hold=s["hold"], distribution_weights=s["distribution_weights"], squeeze_n=s["squeeze_force_n"],
        graph=sc.graph, k_pv_per_s=b["k_pv_per_s"], k_bp_per_s=b["k_bp_per_s"],
        consensus_gain=b["consensus_gain"], dt_s=sc.dt_s, m_hat_period_s=b["m_hat_period_s"])
    return sim, environment, team


# --- the run -----------------------------------------------------------------------

FAST_COLUMNS = ("f_hat_0", "f_hat_1", "f_ref_0", "f_ref_1", "f_e_0", "f_e_1", "f_recv_0", "f_recv_1",
                "phi_v0", "phi_x0", "phi_v1", "phi_x1")
"""Signals kept at every step (for lags and the PE check): predicted force at the master
(N), ``F_e_ref`` of the operator's current motion, the slave's actual ``F_e``, the
measured force as the master would receive it, and the filtered regressor's free entries."""
PHASES = ("master", "kinematics", "estimator", "slave_arc_distribution", "bases", "physics")


@dataclass
class Recording:
    """Decimated series (K samples) of a run."""

    t: list = field(default_factory=list)
    f_h: list = field(default_factory=list)          # (K, 2) operator force, N
    x_m: list = field(default_factory=list)          # (K, 2) master position from home, m
    x_md: list = field(default_factory=list)         # (K, 2) target (7.40)
    u_m: list = field(default_factory=list)          # (K, 2) master actuator force
    f_hat: list = field(default_factory=list)        # (K, 2) force the operator is shown (prediction or delayed F_e)
    f_e: list = field(default_factory=list)          # (K, 2) slave's actual F_e
    f_ref: list = field(default_factory=list)        # (K, 2) F_e_ref
    theta_e: list = field(default_factory=list)      # (K, 6)
    theta_m: list = field(default_factory=list)      # (K, 4)
    theta_o: list = field(default_factory=list)      # (K, 4)
    gamma_max: list = field(default_factory=list)    # (K,) lambda_max(Gamma_e)
    x_o: list = field(default_factory=list)          # (K, 2) object, task axes from rest
    x_od: list = field(default_factory=list)         # (K, 2)
    pose: list = field(default_factory=list)         # (K, 4) object pose (simulator truth)
    q: list = field(default_factory=list)            # (K, N, 5)
    ee: list = field(default_factory=list)           # (K, N, 3)
    xp_d: list = field(default_factory=list)         # (K, N, 2)
    grasp_force: list = field(default_factory=list)  # (K, N, 3) end-effector -> object (measured in the simulator)
    internal: list = field(default_factory=list)     # (K, 3N)
    delay_f: list = field(default_factory=list)      # (K,) forward delay now, s
    delay_b: list = field(default_factory=list)      # (K,)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.__dict__.items()}


@dataclass
class RunResult:
    rec: dict
    fast: np.ndarray               # (steps, len(FAST_COLUMNS))
    steps: int
    wall_s: float
    cost_ns: dict
    failed_at_s: float | None
    failure: str | None
    nonfinite_steps: int
    theta_e_within_bounds: bool
    grasp_drift_max_m: float
    master_capped_steps: int
    slave_capped_steps: int
    estimator_capped_steps: int
    estimator_frozen_steps: int
    gamma_max_eig: float
    theta_e_final: list
    theta_m_final: list
    theta_o_final: list
    yaw_error_max_rad: float
    master_stop_hits: int


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


def _bound_failure(b: Bounds, x_m, x_md, object_error_m: float, force_n: float, drift_m: float) -> str | None:
    """The first bound of ``run.bounds`` the step crosses, in words (None: within bounds)."""
    xm, xd = max(abs(x_m[0]), abs(x_m[1])), max(abs(x_md[0]), abs(x_md[1]))
    if xm > b.master_position_max_m:
        return f"master left its workspace bound: |x_m| = {xm:.4g} m > run.bounds.master_position_max_m = " \
               f"{b.master_position_max_m} m"
    if xd > b.master_position_max_m:
        return f"master target left its workspace bound: |x_md| = {xd:.4g} m > run.bounds.master_position_max_m = " \
               f"{b.master_position_max_m} m"
    if object_error_m > b.object_error_max_m:
        return f"object error {object_error_m:.4g} m > run.bounds.object_error_max_m = {b.object_error_max_m} m"
    if force_n > b.force_max_n:
        return f"slave force {force_n:.4g} N > run.bounds.force_max_n = {b.force_max_n} N"
    if drift_m > b.grasp_drift_max_m:
        return f"grasp drift {drift_m:.4g} m > run.bounds.grasp_drift_max_m = {b.grasp_drift_max_m} m"
    return None


def simulate(sc: ArcScenario, *, progress: bool = True) -> RunResult:
    """Run the two sites in lock step on one virtual clock.

    Each period ``t_k``: the master site reads its device, takes the newest
    ``theta_e_hat`` (ARC) or measured force (baseline) that has arrived,
    steps the target (7.40) and the master law (7.44), commands the device and
    sends ``x_m``; the slave site takes the newest ``x_m(t - T_f)``, steps its
    laws on its sensors and the simulator, and sends ``theta_e_hat`` and
    ``F_e`` back. The first failure (a bound of ``run.bounds``, a non-finite
    value, a refused command) ends the run cleanly.
    """
    from hapbridge.sim_devices.clock import FakeClock

    dt = sc.dt_s
    steps = max(1, int(round(sc.duration_s / dt)))
    clock = FakeClock()
    dev, target, master = build_master_site(sc, clock)
    sim, environment, team = build_slave_site(sc)
    theta_true = sc.theta_e_true()
    k_m = sc.k_m
    arc_mode = sc.mode == "arc"
    grid = np.arange(steps + 1) * dt
    t_f_all = sc.delay_forward.values(grid).tolist()
    t_b_all = sc.delay_backward.values(grid).tolist()
    x_bus = DelayedSignals(1, 2, dt, max(t_f_all) + dt)
    back_bus = DelayedSignals(1, 8, dt, max(t_b_all) + dt)         # theta_e_hat (6) and F_e (2)
    lo_e, hi_e = sc.estimator["theta_min"], sc.estimator["theta_max"]
    b = sc.bounds
    rec_every = max(1, int(round(1.0 / (sc.record_hz * dt))))
    rec = Recording()
    fast: list[tuple] = []
    cost = dict.fromkeys(PHASES, 0)
    failed_at = failure = None
    nonfinite = 0
    within = True
    drift_max = 0.0
    yaw_max = 0.0
    yaw0 = float(sc.object_pose0[3])
    ns = time.perf_counter_ns
    bar = Progress(f"arc {sc.mode}", steps) if progress else None
    dev.open()
    dev.activate()
    back_bus.push([[*team.theta_e, 0.0, 0.0]])
    out = sim.output()
    k = 0
    wall0 = time.perf_counter()
    try:
        for k in range(steps):
            t = k * dt
            c0 = ns()
            # --- master site ------------------------------------------------------------
            sample = dev.read()
            x_m = sample.position_m.tolist()
            v_m = sample.velocity_m_s.tolist()
            f_h = sample.force_n.tolist()
            recv = back_bus.read(0, max(t_b_all[k] - dt, 0.0)).tolist()     # newest that has arrived by t
            theta_recv, f_recv = recv[:6], recv[6:]
            if arc_mode:
                env_target = predict_force(theta_recv, target.x, target.v, k_m)      # (7.40) with (7.39)
            else:
                env_target = f_recv                                                   # delayed measured force
            x_md, v_md, a_md = target.step(f_h, env_target, dt)
            u = master.step(x_m, v_m, f_h, x_md, v_md, a_md, dt)
            shown = predict_force(theta_recv, x_m, v_m, k_m) if arc_mode else f_recv
            if not (math.isfinite(u[0]) and math.isfinite(u[1])):
                nonfinite += 1
                failure, failed_at = f"master law gave a non-finite force at t = {t:.3f} s", t
                break
            dev.command_force(u)
            x_bus.push([x_m])
            c1 = ns()
            # --- slave site ---------------------------------------------------------------
            x_recv = x_bus.read(0, t_f_all[k]).tolist()
            f_e = environment.contact_force(out.object_pose, out.object_twist)   # contact force sensor (assumption 5)
            team.sense(out.q, out.eta)
            c2 = ns()
            theta_e = team.estimate(f_e)
            c3 = ns()
            team.object_wrench(x_recv, f_e)
            c4 = ns()
            team.bases()
            tau = team.torques()
            c5 = ns()
            if not math.isfinite(float(np.add.reduce(tau, axis=None))):
                nonfinite += 1
                failure, failed_at = f"slave laws gave a non-finite torque at t = {t:.3f} s", t
                break
            out = sim.step(tau)
            c6 = ns()
            back_bus.push([[*theta_e, *f_e]])
            clock.advance(dt)
            cost["master"] += c1 - c0
            cost["kinematics"] += c2 - c1
            cost["estimator"] += c3 - c2
            cost["slave_arc_distribution"] += c4 - c3
            cost["bases"] += c5 - c4
            cost["physics"] += c6 - c5
            # --- checks and records ---------------------------------------------------------
            if within:
                for lo, v, hi in zip(lo_e, theta_e, hi_e):
                    if not lo <= v <= hi:
                        within = False
            f_ref = environment_force(theta_true, (k_m * x_m[0], k_m * x_m[1]), (k_m * v_m[0], k_m * v_m[1]))
            (pv0, px0, _), (pv1, px1, _) = team.estimator.regressor_f
            fast.append((*shown, *f_ref, *f_e, *f_recv, pv0, px0, pv1, px1))
            drift = out.grasp_drift_max_m
            drift_max = drift if drift > drift_max else drift_max
            yaw = abs(out.object_pose[3] - yaw0)
            yaw_max = yaw if yaw > yaw_max else yaw_max
            xo, xod, w = team.x_o, team.x_od, team.wrench
            e_o = math.hypot(xo[0] - xod[0], xo[1] - xod[1])
            worst_f = max(abs(w[0]), abs(w[1]), abs(w[2]), abs(w[3]))
            record = k % rec_every == 0
            if record:
                worst_f = max(worst_f, float(np.abs(team.ee_forces).max()))
            if not (math.isfinite(e_o) and math.isfinite(worst_f) and math.isfinite(drift)):
                nonfinite += 1
                failure = "non-finite state"
            elif (abs(x_m[0]) > b.master_position_max_m or abs(x_m[1]) > b.master_position_max_m
                  or abs(x_md[0]) > b.master_position_max_m or abs(x_md[1]) > b.master_position_max_m
                  or e_o > b.object_error_max_m or worst_f > b.force_max_n or drift > b.grasp_drift_max_m):
                failure = _bound_failure(b, x_m, x_md, e_o, worst_f, drift)
            if failure is not None:
                failure = f"{failure} at t = {t + dt:.3f} s"
                failed_at = t + dt
            if record or failure is not None:
                rec.t.append(t)
                rec.f_h.append(f_h)
                rec.x_m.append(x_m)
                rec.x_md.append(x_md)
                rec.u_m.append(u)
                rec.f_hat.append(shown)
                rec.f_e.append(f_e)
                rec.f_ref.append(f_ref)
                rec.theta_e.append(list(theta_e))
                rec.theta_m.append(master.theta)
                rec.theta_o.append(team.object_arc.theta)
                rec.gamma_max.append(team.estimator.covariance_max_eig())
                rec.x_o.append(xo)
                rec.x_od.append(xod)
                rec.pose.append(out.object_pose.tolist())
                rec.q.append(out.q.tolist())
                rec.ee.append(out.ee_pos_m.tolist())
                rec.xp_d.append(team.xp_d.tolist())
                rec.grasp_force.append(out.grasp_force_n.tolist())
                rec.internal.append(out.internal_force_n.tolist())
                rec.delay_f.append(t_f_all[k])
                rec.delay_b.append(t_b_all[k])
            if failure is not None:
                break
            if bar is not None:
                bar.update(k + 1)
    except (DeviceError, DeviceCommandError, np.linalg.LinAlgError, ValueError, ZeroDivisionError) as exc:
        failure, failed_at = f"{type(exc).__name__} at t = {k * dt:.3f} s: {exc}", k * dt
        nonfinite += int(isinstance(exc, (np.linalg.LinAlgError, ZeroDivisionError)))
    finally:
        dev.close()
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.close()
    done = k + 1 if failure is None or failed_at > k * dt else k     # steps whose results exist
    return RunResult(
        rec=rec.arrays(), fast=np.array(fast, dtype=float).reshape(-1, len(FAST_COLUMNS))[:max(done, 0)], steps=done, wall_s=wall, cost_ns=cost,
        failed_at_s=None if failed_at is None else round(failed_at, 9), failure=failure, nonfinite_steps=nonfinite,
        theta_e_within_bounds=within, grasp_drift_max_m=drift_max, master_capped_steps=master.capped_steps,
        slave_capped_steps=team.object_arc.capped_steps,
        estimator_capped_steps=team.estimator.forgetting_capped_steps,
        estimator_frozen_steps=team.estimator.frozen_steps, gamma_max_eig=team.estimator.covariance_max_eig(),
        theta_e_final=list(team.theta_e), theta_m_final=list(master.theta), theta_o_final=list(team.object_arc.theta),
        yaw_error_max_rad=yaw_max, master_stop_hits=getattr(dev, "stop_hits", 0))


# --- summary -------------------------------------------------------------------------


def remove_periodic(x: np.ndarray, dt_s: float, omegas_rad_per_s, harmonics: int = 5) -> np.ndarray:
    """``x`` (K, m) minus its least-squares fit by ``sin``/``cos`` at every ``k w`` (``k = 1..harmonics``)."""
    x = np.asarray(x, dtype=float)
    t = np.arange(x.shape[0]) * dt_s
    w = sorted({round(k * float(o), 12) for o in omegas_rad_per_s if o > 0 for k in range(1, harmonics + 1)})
    if not w:
        return x - x.mean(axis=0)
    basis = np.column_stack([np.ones_like(t)] + [f(v * t) for v in w for f in (np.sin, np.cos)])
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    return x - basis @ coef


def cross_correlation_lag_s(x: np.ndarray, y: np.ndarray, dt_s: float, max_lag_s: float,
                            periodic_rad_per_s=()) -> tuple[float, float]:
    """Lag of ``y`` behind ``x`` at the peak of their cross-correlation (s; > 0: ``y`` later).

    A periodic input correlates equally at every multiple of its period (the
    section-7.3 input has period 2 s: a lag of 2 s reads as 0). So the known
    periodic components (``periodic_rad_per_s`` and their harmonics) are
    first projected out of both signals (:func:`remove_periodic`), and the lag
    is the one of what remains, the part the aperiodic probe drives. The
    correlation is summed over the columns, each lag normalised by its overlap
    (unbiased) and by the signals' powers (1 = identical shapes); the peak
    within ``+- max_lag_s`` (at most a third of the record) is refined by a
    parabola through its neighbours.

    Returns
    -------
    lag_s : float
        ``nan`` when nothing aperiodic is left to correlate.
    peak : float
        The normalised correlation at the peak.
    """
    x = remove_periodic(x, dt_s, periodic_rad_per_s)
    y = remove_periodic(y, dt_s, periodic_rad_per_s)
    n = x.shape[0]
    m = int(min(round(max_lag_s / dt_s), n // 3))
    power = math.sqrt(float((x * x).sum()) * float((y * y).sum())) / max(n, 1)
    if m < 1 or not power > 1e-18:
        return math.nan, math.nan
    size = 1 << int(np.ceil(np.log2(2 * n)))
    cc = np.zeros(2 * m + 1)
    for c in range(x.shape[1]):
        full = np.fft.irfft(np.conj(np.fft.rfft(x[:, c], size)) * np.fft.rfft(y[:, c], size), size)
        cc += np.concatenate((full[-m:], full[:m + 1]))            # lags -m .. m: sum_t x(t) y(t + lag)
    cc /= (n - np.abs(np.arange(-m, m + 1))) * power
    i = int(np.argmax(cc))
    frac = 0.0
    if 0 < i < 2 * m:
        a, b, c = cc[i - 1], cc[i], cc[i + 1]
        den = a - 2 * b + c
        frac = 0.5 * (a - c) / den if den != 0 else 0.0
    return (i - m + frac) * dt_s, float(cc[i])


LAG_MIN_CORRELATION = 0.7
"""A cross-correlation lag is reported only when the normalised correlation at its peak reaches this."""
LAG_MIN_APERIODIC_SHARE = 1e-3
"""... and when at least this share of each signal's power is left after the periodic input is projected
out (the shipped 0.2 N probe leaves ~4e-3; the thesis' input alone leaves 6e-7 to 1.3e-4: docs/arc.md)."""


def aperiodic_share(x: np.ndarray, dt_s: float, omegas_rad_per_s) -> float:
    """The share of the (de-meaned) power of ``x`` left after :func:`remove_periodic`."""
    x = np.asarray(x, dtype=float)
    total = float(np.sum((x - x.mean(axis=0)) ** 2))
    if total == 0.0:
        return 0.0
    r = remove_periodic(x, dt_s, omegas_rad_per_s)
    return float(np.sum(r * r)) / total


def _lead_beyond_delay(f_hat: np.ndarray, f_e: np.ndarray, t: np.ndarray, t_f: np.ndarray, after: np.ndarray,
                       dt: float, max_s: float = 0.1) -> dict:
    """How far the prediction leads the slave's force *beyond* the forward delay, for any delay profile.

    The slave's ``F_e(t)`` is the environment's answer to the master position
    sent at ``t - T_f(t)``; with the estimate converged it equals the
    prediction made then, ``F_e_hat(t - T_f(t) - delta)``, where ``delta`` is
    what ``H_r`` and the object's tracking add. ``delta`` is the offset in
    ``[0, max_s]`` that minimises the RMS of the difference (no cross-correlation:
    this holds for a time-varying ``T_f`` too).
    """
    if after.sum() < 10:
        return {"force_prediction_lead_beyond_delay_ms": None, "slave_force_vs_delayed_prediction_rms_n": None}
    best = (math.inf, 0.0)
    te = t[after]
    for delta in np.arange(0.0, max_s + dt / 2, dt):
        ts = te - t_f[after] - delta
        pred = np.column_stack([np.interp(ts, t, f_hat[:, a]) for a in range(2)])
        err = float(np.sqrt(np.mean(np.sum((f_e[after] - pred) ** 2, axis=1))))
        best = min(best, (err, float(delta)))
    return {"force_prediction_lead_beyond_delay_ms": 1e3 * best[1], "slave_force_vs_delayed_prediction_rms_n": best[0]}


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _pe_min_eig(phi: np.ndarray, dt_s: float, window_s: float) -> float | None:
    """Smallest eigenvalue over sliding windows of ``(1/T_w) int phi_f phi_f^T`` (7.38), per axis block
    of the estimated (free) parameters ``[x_dot_f, x_f]`` (units m^2/s^2 and m^2 mixed)."""
    w = int(round(window_s / dt_s))
    if phi.shape[0] < w or w < 2:
        return None
    worst = math.inf
    for a in range(2):
        v, x = phi[:, 2 * a], phi[:, 2 * a + 1]
        prods = np.column_stack((v * v, v * x, x * x))
        cs = np.vstack((np.zeros(3), np.cumsum(prods, axis=0)))
        stride = max(1, w // 10)
        sums = (cs[w::stride] - cs[:-w:stride]) / w                    # window means
        p, r, s = sums[:, 0], sums[:, 1], sums[:, 2]
        lam = 0.5 * (p + s) - np.sqrt(0.25 * (p - s) ** 2 + r * r)     # smaller eigenvalue of [[p, r], [r, s]]
        worst = min(worst, float(lam.min()))
    return worst


def summarize(sc: ArcScenario, res: RunResult) -> dict:
    """The summary keys of issue 9 (and more). Errors, lags and the PE check use the
    samples after ``run.transient_s``; they are ``null`` when the run ended before."""
    r = res.rec
    t = r["t"]
    dt = sc.dt_s
    fast = res.fast
    n = sc.n_robots
    t_fast = np.arange(fast.shape[0]) * dt
    after_f = t_fast >= sc.transient_s
    after = t >= sc.transient_s if t.size else np.zeros(0, dtype=bool)
    theta_true = sc.theta_e_true()
    f_hat, f_ref, f_e, f_recv = fast[:, 0:2], fast[:, 2:4], fast[:, 4:6], fast[:, 6:8]
    enough = int(after_f.sum()) > int(2 * sc.lag_search_s / dt) + 10

    periodic = _operator_frequencies(sc)
    notes = {}

    def lag_ms(name, x, y):
        if not enough:
            notes[name] = f"not measured: fewer than {2 * sc.lag_search_s:g} s of samples after run.transient_s"
            return None
        xa, ya = x[after_f], y[after_f]
        share = min(aperiodic_share(xa, dt, periodic), aperiodic_share(ya, dt, periodic))
        if not share >= LAG_MIN_APERIODIC_SHARE:
            notes[name] = (f"not measured: only {share:.1e} of the signal power is not the periodic input "
                           f"(< {LAG_MIN_APERIODIC_SHARE:g}); a lag that is a multiple of the input's period cannot "
                           "be told from another -- add a probe to the operator")
            return None
        lag, peak = cross_correlation_lag_s(xa, ya, dt, sc.lag_search_s, periodic)
        if not (math.isfinite(lag) and peak >= LAG_MIN_CORRELATION):
            notes[name] = (f"not a single lag: the correlation peaks at {1e3 * lag:.1f} ms with only {peak:.2f} "
                           f"(< {LAG_MIN_CORRELATION}); e.g. a time-varying delay warps one signal against the other")
            return None
        return 1e3 * lag

    pred_err = np.linalg.norm(f_hat[after_f] - f_ref[after_f], axis=1)
    master_err = np.linalg.norm(r["x_m"] - r["x_md"], axis=1) if t.size else np.zeros(0)
    obj_err = np.linalg.norm(r["x_o"] - r["x_od"], axis=1) if t.size else np.zeros(0)
    internal = np.linalg.norm(r["internal"], axis=1) if t.size else np.zeros(0)
    plat_err = np.linalg.norm(r["q"][:, :, 0:2] - r["xp_d"], axis=2) if t.size else np.zeros((0, n))
    tf = sc.delay_forward.values(t_fast) if t_fast.size else np.zeros(0)
    tb = sc.delay_backward.values(t_fast) if t_fast.size else np.zeros(0)
    series = [r[k] for k in ("x_m", "x_md", "u_m", "f_hat", "f_e", "theta_e", "theta_m", "theta_o", "x_o", "q",
                             "grasp_force")]
    finite = all(bool(np.isfinite(s).all()) for s in series) and bool(np.isfinite(fast).all())
    sim_time = res.steps * dt
    steps = max(res.steps, 1)
    theta_final = res.theta_e_final
    summary = {
        "scenario": sc.title,
        "controller": sc.mode,
        "duration_s": round(sim_time, 9),
        "dt_s": dt,
        "n_robots": n,
        "delay_s": float(np.mean(tf)) if tf.size else None,
        "delay_backward_s": float(np.mean(tb)) if tb.size else None,
        "delay_profile": {"forward": sc.delay_forward.describe(), "backward": sc.delay_backward.describe()},
        "graph_delay_s": sc.graph.max_delay_s(),
        "failed_at_s": res.failed_at_s,
        "failure": res.failure,
        "theta_e_names": list(THETA_E_NAMES),
        "theta_e_true": theta_true,
        "theta_e_initial": sc.estimator["theta_initial"],
        "theta_e_final": theta_final,
        "theta_e_error_final": [abs(a - b) for a, b in zip(theta_final, theta_true)],
        "theta_e_within_bounds": res.theta_e_within_bounds,
        "force_prediction_rms_n": _rms(pred_err),
        "force_prediction_lag_ms": lag_ms("force_prediction_lag_ms", f_ref, f_hat),
        "force_prediction_lead_ms": lag_ms("force_prediction_lead_ms", f_hat, f_e),
        "raw_force_lag_ms": lag_ms("raw_force_lag_ms", f_ref, f_recv),
        **_lead_beyond_delay(f_hat, f_e, t_fast, tf, after_f, dt),
        "master_error_rms_m": _rms(master_err[after]) if after.any() else None,
        "object_error_rms_m": _rms(obj_err[after]) if after.any() else None,
        "internal_force_rms_n": _rms(internal[after]) if after.any() else None,
        "platform_error_rms_m": [_rms(plat_err[after, i]) for i in range(n)] if after.any() else None,
        "platform_error_max_m": plat_err.max(axis=0).tolist() if t.size else None,
        "pe_min_eig": _pe_min_eig(fast[after_f, 8:12], dt, sc.pe_window_s),
        "bounded": res.failure is None and finite,
        "nonfinite_steps": res.nonfinite_steps,
        "grasp_drift_max_m": res.grasp_drift_max_m,
        "object_yaw_error_max_rad": res.yaw_error_max_rad,
        "theta_m_true": list(_master_truth(sc)),
        "theta_m_final": res.theta_m_final,
        "theta_o_final": res.theta_o_final,
        "estimator_covariance_max_eig": res.gamma_max_eig,
        "estimator_forgetting_capped_steps": res.estimator_capped_steps,
        "estimator_frozen_steps": res.estimator_frozen_steps,
        "master_robust_capped_steps": res.master_capped_steps,
        "slave_robust_capped_steps": res.slave_capped_steps,
        "master_end_stop_steps": res.master_stop_hits,
        "object_error_max_m": float(obj_err[after].max()) if after.any() else None,
        "master_error_max_m": float(master_err[after].max()) if after.any() else None,
        "wall_time_s": res.wall_s,
        "realtime_factor": sim_time / res.wall_s if res.wall_s > 0 else None,
        "cost_per_step_us": {f"{k}_us": v / 1e3 / steps for k, v in res.cost_ns.items()},
        "lag_notes": notes,
        "metrics_after_s": sc.transient_s,
        "bounds": sc.bounds.__dict__,
    }
    return summary


def _operator_frequencies(sc: ArcScenario) -> list[float]:
    """The angular frequencies (rad/s) of the master operator's periodic input (a ``sines`` operator,
    the default being section 7.3's), projected out before lags are read."""
    op = sc.master_device["options"].get("operator")
    if op is None:
        return [math.pi]
    if isinstance(op, dict) and op.get("kind", "sines") == "sines":
        return [float(w) for w in op.get("omega_rad_per_s", [])]
    return []


def _master_truth(sc: ArcScenario) -> tuple[float, ...]:
    """``theta_m = [m1, m2, I1, I2]`` of the simulated master arm (its options or their defaults)."""
    o = sc.master_device["options"]
    m = o.get("link_masses_kg", (1.0, 1.0))
    i = o.get("link_inertias_kgm2", (0.2, 0.2))
    return (float(m[0]), float(m[1]), float(i[0]), float(i[1]))


def run_scenario(data: dict, *, source=None, out_dir, overrides=None) -> dict:
    """Validate, simulate, summarise and write the outputs of one chapter-7 scenario.

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : path, optional
        Where it came from (recorded in the summary; trace files are relative to it).
    out_dir : path
        Output folder (created).
    overrides : dict
        ``duration_s``, ``controller`` (a mode name), ``figures`` (bool), ``rrd`` (bool).

    Returns
    -------
    dict
        The summary (also written to ``out_dir/summary.json``).
    """
    from hapbridge.offline import arc_outputs

    overrides = overrides or {}
    base_dir = Path(source).resolve().parent if source is not None else None
    sc = parse_scenario(data, overrides, base_dir=base_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = simulate(sc, progress=True)
    summary = summarize(sc, res)
    summary["source"] = str(source) if source is not None else None
    files = []
    if overrides.get("figures", True) and res.rec["t"].size > 1:
        files += arc_outputs.figures(sc, res, out_dir)
    if overrides.get("rrd", True) and res.rec["t"].size > 1:
        arc_outputs.save_rrd(sc, res, out_dir / "run.rrd")
        files.append("run.rrd")
    summary["files"] = files
    write_json(out_dir / "summary.json", summary)
    return summary
