"""Chapter-3 scenario runner: n masters x m slaves under switching TDPC.

``hapbridge sim SCENARIO.toml --out DIR`` dispatches here for ``kind = "tdpc"``
(the default). The runner turns the scenario into the two site configs a pair
of daemons would run (:func:`site_configs`: one point-mass double per port,
the scenario's ``[controller]`` split by site, its delays at the receivers) and
steps those two sites -- the daemon's own :class:`~hapbridge.bridge.runtime.site.Site`
objects with their channel halves (:mod:`hapbridge.bridge.runtime.ports`), safety
supervisors and receivers -- in lock-step on a fake clock
(:mod:`hapbridge.bridge.runtime.lockstep`). Nothing of the law or of the step
lives here; what this module adds is the scenario format, the summary and the
outputs, all read from the two sites' records:

- plants: :class:`~hapbridge.sim_devices.point_mass.PointMassDevice` doubles, the
  semi-implicit Euler map with ``plant_substeps`` sub-steps per control period
  (a 30 kN/m wall on 0.1-0.5 kg needs them: omega*dt ~ 0.25-0.55 at 1 kHz);
  masters are driven by the spring-damper operator, slaves touch the
  environment (and carry a force sensor: the contact force ``f_e`` is recorded);
- velocities: the plant's, or (``velocity_filter_rad_per_s > 0`` in
  ``[masters]`` / ``[slaves]``) the doubles' estimate from differentiated
  positions through a first-order low-pass, as in the thesis' experiments; the
  ports, and so the channel energy, see that velocity;
- delays: the bridge's. What a site sends at ``t`` is received at ``t`` (no
  network) and released to the other site's channel at ``t + T(t)``, with
  ``T`` the scenario's ``[delay.forward]`` (at the slave) or ``[delay.backward]``
  (at the master); each period a site uses the newest sample released, and
  holds it until the next (:mod:`~hapbridge.bridge.runtime.receiver`). A
  sample sent at step k is used at step k + 1 at the soonest, so the effective
  delay is ``T`` rounded up to whole periods, at least one.
- start and faults: the bridge's. Until a site's first sample arrives its
  remote gain is 0 (the safety supervisor's safe state: the masters feel only
  their PC damping, the slaves hold), then it ramps in over ``safety.ramp_ms``;
  a non-finite law output (the conventional baseline's division) is never
  commanded: the port is faulted, its command ramps out, and it recovers
  re-based (:meth:`~hapbridge.bridge.runtime.safety.SafetySupervisor.law_bad`),
  counted in ``nonfinite_commands_refused``. The sites have no force, slew,
  position or velocity limits (:data:`NO_LIMIT`): the thesis' simulations
  have none.

Outputs in ``--out DIR``: ``summary.json``, PNG figures like the thesis'
(positions, forces, each port's PO and dissipation, contact forces, channel
energy, delays), ``run.rrd`` (the same signals, batched ``send_columns``) and
the two site configs the run was (``master.toml``, ``slave.toml``).

Timing in ``summary.json`` (wall-clock seconds of this process):
``wall_time_s`` and ``realtime_factor`` (= ``duration_s / wall_time_s``)
cover the simulation loop ONLY; ``output_time_s`` is the figures and
``run.rrd``; ``total_wall_time_s`` and ``realtime_factor_total`` cover the
whole :func:`run_scenario` call (validation, set-up, loop, post-processing,
summary, outputs), everything except writing ``summary.json`` itself and the
interpreter's start-up and imports.

Scenario keys (``version = 1``; unknown keys are refused, by name; the
``[controller]`` and ``[delay.*]`` tables use the names and the defaults of a
site config)::

    kind = "tdpc"                    # optional (the default runner)
    title = "..."                    # optional, shown in figures and the summary
    [run]      duration_s, dt_s (0.001; 5e-5 .. 0.01), plant_substeps (10)
    [controller]  mode ("none" | "switching" | "conventional"),
               b_ns_per_m (scalar, or n_m + n_s values: masters first),
               eps (delay-rate bound, 0 <= eps < 2; must be >= each delay's rate
               bound when PCs are on), weights_condition ("per-port" | "aggregate"),
               alpha_v (n_s rows x n_m columns), alpha_f (n_m rows x n_s columns),
               p_n_per_m, d_ns_per_m (slave PD: a number or n_s numbers)
    [delay.forward] / [delay.backward]   see hapbridge.bridge.delay
    [masters]  count, mass_kg (0.1), friction_ns_per_m (0), initial_position_m (0),
               velocity_filter_rad_per_s (0 = plant velocity),
               operator (one table for all, or a list of count tables)
    [slaves]   count, mass_kg, friction_ns_per_m, initial_position_m,
               velocity_filter_rad_per_s
    [environment]  kind = "free" | "wall" (position_m, stiffness_n_per_m,
               damping_ns_per_m, preset), the same wall for every slave

Ports are numbered from 0 in every output (rerun entities ``masters/0/...``,
figure labels, the summary's lists).

Example::

    hapbridge sim scenarios/table3_4_case2.toml --out out/case2 --duration 5
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hapbridge.bridge.config import MAX_RATE_HZ, MIN_RATE_HZ, ControllerConfig
from hapbridge.bridge.delay import DelayProfile, profile_from_table
from hapbridge.bridge.runtime.lockstep import Lockstep
from hapbridge.bridge.runtime.recorder import port_column
from hapbridge.bridge.runtime.site import Site
from hapbridge.control import tdpc
from hapbridge.errors import ConfigError
from hapbridge.offline.progress import Progress
from hapbridge.offline.recording import save_rrd_series, write_site_configs
from hapbridge.outputs import write_json
from hapbridge.sim_devices.models import make_environment, make_operator
from hapbridge.validate import Table, check_number

log = logging.getLogger(__name__)

MODES = tdpc.MODES
"""``none`` (thesis case 0: no PCs), ``switching`` (the division-free switching PCs),
``conventional`` (the division-based baseline (3.24), (3.25))."""
OLD_MODE_NAMES = {"tdpc-switching": "switching", "tdpc-conventional": "conventional"}
"""Spellings of the modes before scenario files and site configs shared one vocabulary."""
WEIGHT_CONDITIONS = tdpc.WEIGHT_CONDITIONS
MAX_PORTS = 64


@dataclass(frozen=True)
class TdpcScenario:
    """A validated chapter-3 scenario (all quantities SI).

    Attributes
    ----------
    n_m, n_s : int
    duration_s, dt_s : float
    substeps : int
    controller : str
        The mode, one of :data:`MODES`.
    b_m, b_s : tuple of float, shapes (n_m,), (n_s,)
    eps : float
    weights_condition : str
    alpha_v : ndarray, shape (n_s, n_m)
    alpha_f : ndarray, shape (n_m, n_s)
    delay_fwd, delay_bwd : DelayProfile
        Master->slave and slave->master delays (same for every pair).
    mass_m, mass_s, friction_m, friction_s, x0_m, x0_s : tuple of float
    operators : tuple
        One external force model per master.
    environment_cfg : dict
        Environment table (one wall model is built per slave).
    kp, kd : tuple of float, shape (n_s,)
    filter_m, filter_s : float
        Velocity-filter cutoff (rad/s) of the masters / slaves; 0 = the plant's
        velocity, > 0 = differentiated positions through ``w_c/(s + w_c)``
        (the thesis' experiments, section 3.3.2).
    weights : WeightCheck
    warnings : tuple of str
    operator_tables : tuple of dict
        The operators' tables (a trace's file made absolute), for the site configs.
    delay_tables : dict
        ``{"forward": table, "backward": table}``, likewise.
    """

    n_m: int
    n_s: int
    duration_s: float
    dt_s: float
    substeps: int
    controller: str
    b_m: tuple
    b_s: tuple
    eps: float
    weights_condition: str
    alpha_v: np.ndarray
    alpha_f: np.ndarray
    delay_fwd: DelayProfile
    delay_bwd: DelayProfile
    mass_m: tuple
    mass_s: tuple
    friction_m: tuple
    friction_s: tuple
    x0_m: tuple
    x0_s: tuple
    operators: tuple
    environment_cfg: dict
    kp: tuple
    kd: tuple
    weights: tdpc.WeightCheck
    filter_m: float = 0.0
    filter_s: float = 0.0
    title: str = ""
    warnings: tuple = field(default=())
    operator_tables: tuple = ()
    delay_tables: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    def wall_position_m(self) -> float | None:
        env = make_environment(self.environment_cfg)
        return getattr(env, "x_w", None)


def load_scenario(data: Mapping[str, Any], *, source: str | Path | None = None,
                  overrides: Mapping[str, Any] | None = None) -> TdpcScenario:
    """Validate a scenario mapping (from TOML) into a :class:`TdpcScenario`.

    Raises
    ------
    ConfigError
        Naming the key, the value and the rule, for anything malformed or
        inconsistent, and for weights failing the per-port test when
        ``weights_condition = "per-port"``.
    """
    overrides = dict(overrides or {})
    base_dir = Path(source).resolve().parent if source is not None else None
    root = Table(data, "")
    root.refuse_old("format", "version = 1")
    version = root.integer("version")
    if version != 1:
        raise ConfigError("version", version, "must be 1")
    root.string("kind", "tdpc", choices=["tdpc"])
    title = root.string("title", "")
    root.refuse_old("channel", "a [controller] table (mode, b_ns_per_m, eps, weights_condition, alpha_v, alpha_f, "
                               "p_n_per_m, d_ns_per_m) and [delay.forward] / [delay.backward], as in a site config")
    duration, dt, substeps = _parse_run(root.table("run"), overrides)
    masters = root.table("masters")
    n_m = masters.integer("count", minimum=1, maximum=MAX_PORTS)
    slaves = root.table("slaves")
    n_s = slaves.integer("count", minimum=1, maximum=MAX_PORTS)
    ctrl = _parse_channel(root.table("controller"), n_m, n_s, overrides)
    delay_t = root.table("delay")
    delays = {d: _delay_table(delay_t.table(d), base_dir) for d in ("forward", "backward")}
    delay_t.reject_unknown()
    fwd, bwd = delays["forward"][1], delays["backward"][1]
    if ctrl["controller"] != "none":
        for name, prof in (("forward", fwd), ("backward", bwd)):
            if prof.max_rate() > ctrl["eps"] + 1e-12:
                raise ConfigError("controller.eps", ctrl["eps"],
                                  f"must be >= the {name} delay's rate bound {prof.max_rate():.4g} "
                                  "(observers (3.39)/(3.40) need eps >= |dT/dt|)")
    check = tdpc.check_weights(ctrl["alpha_v"], ctrl["alpha_f"], ctrl["b_m"], ctrl["b_s"])
    warning = check.enforce(ctrl["weights_condition"])
    m = _parse_ports(masters, n_m)
    op_raw = masters.raw("operator", required=True)
    op_cfgs = op_raw if isinstance(op_raw, list) else [op_raw] * n_m
    if len(op_cfgs) != n_m:
        raise ConfigError("masters.operator", op_raw, f"must be one table or a list of {n_m} tables")
    operators = tuple(make_operator(c, base_dir=base_dir, key="masters.operator") for c in op_cfgs)
    masters.reject_unknown()
    slaves.refuse_old("controller", "controller.p_n_per_m and controller.d_ns_per_m")
    sl = _parse_ports(slaves, n_s)
    slaves.reject_unknown()
    env_cfg = root.raw("environment", {"kind": "free"})
    if not isinstance(env_cfg, Mapping):
        raise ConfigError("environment", env_cfg, "must be a table (kind = \"free\" or \"wall\")")
    env_cfg = dict(env_cfg)
    env_t = Table(env_cfg, "environment")
    if env_t.has("kind") and env_cfg["kind"] not in ("free", "wall"):
        raise ConfigError("environment.kind", env_cfg["kind"], "must be 'free' or 'wall'")
    make_environment(env_cfg)          # validates (names the key)
    root.reject_unknown()
    return TdpcScenario(
        n_m=n_m, n_s=n_s, duration_s=duration, dt_s=dt, substeps=substeps, controller=ctrl["controller"],
        b_m=ctrl["b_m"], b_s=ctrl["b_s"], eps=ctrl["eps"], weights_condition=ctrl["weights_condition"],
        alpha_v=ctrl["alpha_v"], alpha_f=ctrl["alpha_f"], delay_fwd=fwd, delay_bwd=bwd, mass_m=m["mass"],
        mass_s=sl["mass"], friction_m=m["friction"], friction_s=sl["friction"], x0_m=m["x0"], x0_s=sl["x0"],
        operators=operators, environment_cfg=env_cfg, kp=ctrl["kp"], kd=ctrl["kd"], weights=check,
        filter_m=m["filter"], filter_s=sl["filter"], title=title, warnings=(warning,) if warning else (),
        operator_tables=tuple(_resolved(c, base_dir) for c in op_cfgs),
        delay_tables={d: t for d, (t, _) in delays.items()},
    )


def _parse_run(run: Table, overrides: Mapping[str, Any]) -> tuple[float, float, int]:
    """``[run]``: the duration (or ``--duration``), the control period and the plant's sub-steps."""
    duration = run.number("duration_s", positive=True)
    if overrides.get("duration_s") is not None:
        duration = check_number("--duration", overrides["duration_s"], positive=True)
    run.refuse_old("control_dt_s", "run.dt_s")
    dt = run.number("dt_s", 0.001, positive=True, le=1.0 / MIN_RATE_HZ)
    if dt < 1.0 / MAX_RATE_HZ:
        raise ConfigError("run.dt_s", dt, f"must be >= {1.0 / MAX_RATE_HZ:g} s (a site runs at most {MAX_RATE_HZ:g} Hz)")
    substeps = run.integer("plant_substeps", 10, minimum=1, maximum=1000)
    if duration / dt > 5e7:
        raise ConfigError("run.duration_s", duration, f"gives {duration / dt:.3g} steps; the limit is 5e7")
    if round(duration / dt) < 1:
        raise ConfigError("--duration" if overrides.get("duration_s") is not None else "run.duration_s", duration,
                          f"is shorter than one control step (dt_s = {dt} s)")
    run.reject_unknown()
    return duration, dt, substeps


def _parse_channel(ch: Table, n_m: int, n_s: int, overrides: Mapping[str, Any]) -> dict:
    """``[controller]``: the names and the defaults of a site config's (one default each, in
    :mod:`hapbridge.control.tdpc`), with ``b_ns_per_m`` for every port (masters first)."""
    if isinstance(ch.data.get("mode"), str) and ch.data["mode"] in OLD_MODE_NAMES:
        raise ConfigError(ch.key("mode"), ch.data["mode"], f"is no longer read; use \"{OLD_MODE_NAMES[ch.data['mode']]}\"")
    controller = ch.string("mode", ControllerConfig.mode, choices=list(MODES))
    if overrides.get("controller") is not None:
        controller = overrides["controller"]
        if controller not in MODES:
            hint = f" (now \"{OLD_MODE_NAMES[controller]}\")" if controller in OLD_MODE_NAMES else ""
            raise ConfigError("--controller", controller, f"must be one of {list(MODES)}{hint}")
    b_raw = ch.raw("b_ns_per_m", tdpc.B_NS_PER_M)
    if isinstance(b_raw, (list, tuple)):
        if len(b_raw) != n_m + n_s:
            raise ConfigError("controller.b_ns_per_m", b_raw,
                              f"must be a number or a list of {n_m + n_s} numbers (masters first, then slaves)")
        b_all = [check_number("controller.b_ns_per_m", b, positive=True) for b in b_raw]
    else:
        b_all = [check_number("controller.b_ns_per_m", b_raw, positive=True)] * (n_m + n_s)
    ch.refuse_old("delay_rate_bound", "controller.eps")
    ch.refuse_old("accept_aggregate", 'controller.weights_condition = "aggregate"')
    out = {"controller": controller, "b_m": tuple(b_all[:n_m]), "b_s": tuple(b_all[n_m:]),
           "eps": tdpc.check_eps("controller.eps", ch.raw("eps", ControllerConfig.eps)),
           "weights_condition": ch.string("weights_condition", ControllerConfig.weights_condition,
                                          choices=WEIGHT_CONDITIONS),
           "alpha_v": ch.matrix("alpha_v", n_s, n_m, what="n_slaves rows x n_masters columns"),
           "alpha_f": ch.matrix("alpha_f", n_m, n_s, what="n_masters rows x n_slaves columns")}
    for name in ("alpha_v", "alpha_f"):
        if (out[name] < 0).any():
            raise ConfigError(f"controller.{name}", out[name].tolist(), "weights must be >= 0")
    out["kp"] = tuple(ch.per_item("p_n_per_m", n_s, tdpc.P_N_PER_M, nonneg=True))
    out["kd"] = tuple(ch.per_item("d_ns_per_m", n_s, tdpc.D_NS_PER_M, nonneg=True))
    ch.reject_unknown()
    return out


def _parse_ports(t: Table, n: int) -> dict:
    """``[masters]`` / ``[slaves]``: the point masses (their masses default to table 3.1's 0.1 kg)."""
    return {"mass": tuple(t.per_item("mass_kg", n, 0.1, positive=True)),
            "friction": tuple(t.per_item("friction_ns_per_m", n, 0.0, nonneg=True)),
            "x0": tuple(t.per_item("initial_position_m", n, 0.0)),
            "filter": t.number("velocity_filter_rad_per_s", 0.0, nonneg=True)}


def _delay_table(t: Table, base_dir: Path | None) -> tuple[dict, DelayProfile]:
    """A ``[delay.*]`` table (a trace's file made absolute) and its profile."""
    return _resolved(t.data, base_dir), profile_from_table(t, base_dir=base_dir)


def _resolved(table: Mapping[str, Any], base_dir: Path | None) -> dict:
    """A copy of a table whose ``file`` entries (at any depth) are absolute paths."""
    out = {}
    for k, v in table.items():
        if k == "file" and isinstance(v, str) and base_dir is not None and not Path(v).is_absolute():
            v = str((base_dir / v).resolve())
        elif isinstance(v, Mapping):
            v = _resolved(v, base_dir)
        out[k] = v
    return out


# --- the two sites the runner steps ------------------------------------------------

NO_LIMIT = 1e12
"""Every safety limit of the runner's sites (force in N, slew in N per period, position in m,
velocity in m/s, remote values): the thesis' simulations have none, so none acts; the rest of
``[safety]`` (watchdog, ramps, recovery) is the site config's default, as a daemon runs it."""


def _port_device(role: str, i: int, sc: TdpcScenario) -> dict:
    """``[[devices]]`` entry ``i`` of a site: a 1-DOF point-mass double on the scenario's plant."""
    master = role == "master"
    opts = {"mass_kg": (sc.mass_m if master else sc.mass_s)[i],
            "friction_ns_per_m": (sc.friction_m if master else sc.friction_s)[i],
            "initial_position_m": (sc.x0_m if master else sc.x0_s)[i],
            "substeps": sc.substeps, "nominal_rate_hz": 1.0 / sc.dt_s, "max_force_n": NO_LIMIT,
            "velocity_filter_rad_per_s": sc.filter_m if master else sc.filter_s}
    if master:
        opts["operator"] = dict(sc.operator_tables[i])
    else:
        opts["force_sensor"] = True          # the contact force f_e, for the records
        opts["environment"] = dict(sc.environment_cfg)
    return {"name": f"{role}-{i}", "type": "point-mass", "port": i, "axis": 0, "max_force_n": NO_LIMIT,
            "max_force_step_n": NO_LIMIT, "options": opts}


def site_configs(sc: TdpcScenario, *, session: int = 3001) -> tuple[dict, dict]:
    """The two site configs (TOML tables, ``version = 1``) of a scenario: one point-mass
    double per port with the scenario's masses, operators and walls, the scenario's
    ``[controller]`` split by site, its ``[delay.forward]`` at the slave and
    ``[delay.backward]`` at the master, no limits (:data:`NO_LIMIT`), rerun off, and a TCP
    link on 127.0.0.1:7450 (what two daemons would use; the runner joins them in-process).

    Returns
    -------
    master, slave : dict
        Valid input of :func:`~hapbridge.bridge.config.parse_site_config`.
    """
    safety = {"max_velocity_m_s": NO_LIMIT, "max_position_m": NO_LIMIT, "max_remote_abs": NO_LIMIT}
    av, af = sc.alpha_v.tolist(), sc.alpha_f.tolist()
    out = []
    for role, n, b, b_remote, direction, link in (
            ("master", sc.n_m, sc.b_m, sc.b_s, "backward", {"kind": "tcp", "listen": "127.0.0.1:7450"}),
            ("slave", sc.n_s, sc.b_s, sc.b_m, "forward", {"kind": "tcp", "connect": "127.0.0.1:7450"})):
        ctrl = {"mode": sc.controller, "eps": sc.eps, "weights_condition": sc.weights_condition, "alpha_v": av,
                "alpha_f": af, "b_ns_per_m": list(b), "b_remote_ns_per_m": list(b_remote),
                "p_n_per_m": list(sc.kp), "d_ns_per_m": list(sc.kd)}
        out.append({"version": 1, "role": role, "session": session,
                    "loop": {"rate_hz": 1.0 / sc.dt_s, "priority": 0}, "controller": ctrl,
                    "devices": [_port_device(role, i, sc) for i in range(n)], "link": link,
                    "delay": {direction: dict(sc.delay_tables[direction])}, "safety": dict(safety),
                    "monitor": {"rerun": "off"}})
    return out[0], out[1]


@dataclass
class SimResult:
    """Recorded signals of one run, one row per control step (arrays of shape (steps,)
    or (n_ports, steps)). ``wall_time_s`` is the simulation loop alone."""

    t_s: np.ndarray
    signals: dict[str, np.ndarray]
    steps: int
    wall_time_s: float
    nonfinite_commands: int
    substep_loops: int
    first_nonfinite_s: float | None
    records: dict = field(default_factory=dict)
    """Per role, ``(rows, column -> index)``: every record of the two sites."""


MASTER_SIGNALS = ("x_m", "v_m", "f_m", "f_mc", "f_pc", "p_obs_m", "active_m", "diss_m")
SLAVE_SIGNALS = ("x_s", "v_s", "f_s", "v_sc", "v_pc", "x_cmd", "p_obs_s", "active_s", "diss_s", "f_e", "f_tent")
_FROM_MASTER = {"x_m": "pos_m", "v_m": "vel_m_s", "f_m": "f_m_n", "f_mc": "f_mc_n", "f_pc": "f_pc_n",
                "p_obs_m": "pobs_w", "active_m": "pc_active", "diss_m": "diss_j"}
_FROM_SLAVE = {"x_s": "pos_m", "v_s": "vel_m_s", "f_s": "f_s_n", "v_sc": "v_sc_m_s", "v_pc": "v_pc_m_s",
               "x_cmd": "x_cmd_m", "p_obs_s": "pobs_w", "active_s": "pc_active", "diss_s": "diss_j",
               "f_e": "fmeas_n"}
"""Signal -> the site's record column (per port ``column[i]``)."""


def _available_memory_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (bytes), or None where there is none."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def simulate(sc: TdpcScenario, *, progress: Progress | None = None) -> SimResult:
    """Run the scenario's two sites (:func:`site_configs`, :func:`build_sites`) on virtual time
    and derive every signal from their records.

    Parameters
    ----------
    sc : TdpcScenario
    progress : Progress, optional

    Returns
    -------
    SimResult
    """
    steps = sc.steps
    pair = Lockstep.from_configs(*site_configs(sc))
    width = len(pair.master.columns) + len(pair.slave.columns)
    # peak memory, measured: the records, their joined copy and the signals (~3 copies of 8 B a value)
    need = steps * 24 * width
    avail = _available_memory_bytes()
    if avail is not None and need > avail:
        raise ConfigError("run.duration_s", sc.duration_s,
                          f"needs about {need / 2**30:.1f} GiB for {steps} steps; "
                          f"{avail / 2**30:.1f} GiB are available")
    run = pair.run(steps, progress=None if progress is None else progress.update)
    if progress is not None:
        progress.update(steps)
        progress.close()
    records = {role: _joined(site, run[role]) for role, site in (("master", pair.master), ("slave", pair.slave))}
    return SimResult(t_s=np.arange(steps) * sc.dt_s, signals=_signals(sc, records, pair.period_ns), steps=steps,
                     wall_time_s=run["wall_time_s"],
                     nonfinite_commands=pair.master.sup.nonfinite_commands + pair.slave.sup.nonfinite_commands,
                     substep_loops=sum(getattr(d, "substep_loops", 0) for d in pair.master.devices + pair.slave.devices),
                     first_nonfinite_s=_first_event_s(pair, "nonfinite_command"), records=records)


def _joined(site: Site, chunks: list) -> tuple[np.ndarray, dict[str, int]]:
    rows = np.concatenate(chunks) if chunks else np.zeros((0, len(site.columns)))
    return rows, {c: i for i, c in enumerate(site.columns)}


def _first_event_s(pair: Lockstep, kind: str) -> float | None:
    """The time (s from the first step) of the first event ``kind`` of either site, or None."""
    times = [(t - site.t0_ns) * 1e-9 for site in (pair.master, pair.slave) for t, k, _ in site.sup.events
             if k == kind and site.t0_ns is not None]
    return min(times) if times else None


def _signals(sc: TdpcScenario, records: dict, period_ns: int) -> dict[str, np.ndarray]:
    """The runner's signals (shape (n_ports, steps) or (steps,)) from the two sites' records."""
    (dm, cm), (ds, cs) = records["master"], records["slave"]
    sig: dict[str, np.ndarray] = {}
    for name, col in _FROM_MASTER.items():
        sig[name] = np.vstack([dm[:, cm[port_column(col, i)]] for i in range(sc.n_m)])
    for name, col in _FROM_SLAVE.items():
        sig[name] = np.vstack([ds[:, cs[port_column(col, j)]] for j in range(sc.n_s)])
    with np.errstate(all="ignore"):
        # exact in every mode: switching f_s = f_tent / (1 + K_d/b) with v_pc = f_s/b,
        # conventional f_s = f_tent - K_d v_pc, none v_pc = 0
        sig["f_tent"] = sig["f_s"] + np.asarray(sc.kd)[:, None] * sig["v_pc"]
        sig["energy_j"] = dm[:, cm["energy_j"]] + ds[:, cs["energy_j"]]   # one fake clock: aligned rows
        sig["power_w"] = dm[:, cm["power_w"]] + ds[:, cs["power_w"]]
    t = np.arange(dm.shape[0]) * sc.dt_s
    sig["delay_fwd_s"] = sc.delay_fwd.values(t)
    sig["delay_bwd_s"] = sc.delay_bwd.values(t)
    # the master positions the slaves' velocity commands came from: the sample in use at
    # every slave step was sent its total delay earlier (held between releases; before the
    # first, the start position)
    total = ds[:, cs["delay_total_ms"]]
    fresh = np.isfinite(total)
    sent = np.where(fresh, np.arange(total.size) - np.rint(total * 1e6 / period_ns), -1).astype(np.int64)
    sent = np.maximum.accumulate(np.where(fresh, sent, -1))
    x_m = sig["x_m"]
    x_sent = np.where(sent >= 0, x_m[:, np.clip(sent, 0, None)], x_m[:, :1])
    sig["x_ref_s"] = sc.alpha_v @ x_sent
    return sig


def _pc_gain(active: np.ndarray, num: np.ndarray, den: np.ndarray) -> tuple[float | None, float | None]:
    """Peak ``|num/den|`` and least ``|den|`` over the steps where the PC acted
    (the equivalent damping or admittance of the PC and its divisor)."""
    a = active > 0
    if not a.any():
        return None, None
    n, d = np.abs(num[a]), np.abs(den[a])
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(d > 0, n / d, np.where(n > 0, np.inf, 0.0))
    g = g[~np.isnan(g)]
    return (float(g.max()) if g.size else None), float(np.nanmin(d))


def _transitions(x: np.ndarray, x_w: float | None) -> int:
    """Contact on/off switches of one slave (chatter shows as many)."""
    if x_w is None:
        return 0
    c = x > x_w
    return int(np.count_nonzero(c[1:] != c[:-1]))


def summarize(sc: TdpcScenario, res: SimResult) -> dict[str, Any]:
    """The summary.json contents (SI units; lists one entry per device)."""
    with np.errstate(all="ignore"):       # non-finite values are counted and reported, not warned about
        return _summarize(sc, res)


def _summarize(sc: TdpcScenario, res: SimResult) -> dict[str, Any]:
    s = res.signals
    nonfinite = 0
    first_bad = []
    for v in s.values():
        bad = ~np.isfinite(v)
        n_bad = int(np.count_nonzero(bad))
        if n_bad:
            nonfinite += n_bad
            first_bad.append(int(np.argmax(bad.reshape(-1, res.steps).any(axis=0))))
    first_nonfinite_s = min(first_bad) * sc.dt_s if first_bad else None
    e = s["energy_j"]
    ef = e[np.isfinite(e)]
    track = s["x_s"] - s["x_ref_s"]
    masters = []
    for i in range(sc.n_m):
        gain_m, div_m = _pc_gain(s["active_m"][i], s["f_pc"][i], s["v_m"][i])
        masters.append({
            "position_final_m": float(s["x_m"][i, -1]),
            "pc_active_fraction": float(np.mean(s["active_m"][i])),
            "dissipated_energy_j": float(s["diss_m"][i, -1]),
            "pc_force_peak_n": float(np.nanmax(np.abs(s["f_pc"][i]))) if np.isfinite(s["f_pc"][i]).any() else None,
            "displayed_force_peak_n": float(np.nanmax(np.abs(s["f_m"][i]))) if np.isfinite(s["f_m"][i]).any() else None,
            # equivalent PC damping |f_pc / v_m| (switching: exactly b) and the least |v_m| it acted at
            "pc_gain_peak_ns_per_m": gain_m,
            "pc_divisor_min_abs_m_per_s": div_m,
        })
    slaves = []
    x_w = sc.wall_position_m()
    settle = res.t_s >= 0.75 * sc.duration_s
    for j in range(sc.n_s):
        fe = s["f_e"][j]
        gain_s, div_s = _pc_gain(s["active_s"][j], s["v_pc"][j], s["f_tent"][j])
        slaves.append({
            "position_max_m": float(np.nanmax(s["x_s"][j])),
            "position_final_m": float(s["x_s"][j, -1]),
            "contact_force_peak_n": float(np.nanmax(fe)),
            "contact_force_final_n": float(fe[-1]),
            "contact_force_last_quarter_std_n": float(np.nanstd(fe[settle])),
            "pc_active_fraction": float(np.mean(s["active_s"][j])),
            "dissipated_energy_j": float(s["diss_s"][j, -1]),
            "tracking_rms_m": float(np.sqrt(np.nanmean(track[j] ** 2))),
            "pc_velocity_peak_m_per_s": float(np.nanmax(np.abs(s["v_pc"][j]))) if np.isfinite(s["v_pc"][j]).any() else None,
            # |v_pc / f_tent| (switching: 1/(b + K_d)) and the least |f_tent| (the conventional divisor)
            "pc_gain_peak_m_per_ns": gain_s,
            "pc_divisor_min_abs_n": div_s,
            "contact_transitions": _transitions(s["x_s"][j], x_w),
        })
    w = sc.weights
    return {
        "controller": sc.controller,
        "title": sc.title,
        "n_masters": sc.n_m,
        "n_slaves": sc.n_s,
        "duration_s": sc.duration_s,
        "control_dt_s": sc.dt_s,
        "plant_substeps": sc.substeps,
        "steps": res.steps,
        "wall_time_s": res.wall_time_s,
        "realtime_factor": sc.duration_s / res.wall_time_s if res.wall_time_s > 0 else None,
        "realtime_factor_basis": "simulation loop only (wall_time_s); realtime_factor_total covers the whole run",
        "channel_energy_min_j": float(ef.min()) if ef.size else None,
        "channel_energy_final_j": float(e[-1]),
        "nonfinite_values": nonfinite,
        "nonfinite_commands_refused": res.nonfinite_commands,
        "first_nonfinite_s": first_nonfinite_s,
        "first_nonfinite_command_s": res.first_nonfinite_s,
        "masters": masters,
        "slaves": slaves,
        "weights": {
            "condition": sc.weights_condition,
            "per_port_ok": w.per_port_ok,
            "aggregate_ok": w.aggregate_ok,
            "per_port_values": w.per_port_values,
            "message": w.message,
        },
        "delay": {"forward": sc.delay_fwd.describe(), "backward": sc.delay_bwd.describe(),
                  "rate_bound_eps": sc.eps,
                  "interpolation": "the newest sample released at the receiver (sent at t, released at t + T(t)), "
                                   "held between releases; at least one sample of delay"},
        "plant_substep_loops": res.substep_loops,
        "warnings": list(sc.warnings),
    }


# --- outputs -------------------------------------------------------------------


PLOT_POINTS = 5000     # plotted points per line at most (a 9-inch, 90-dpi axis is ~700 px wide)


def decimate_minmax(t: np.ndarray, y: np.ndarray, max_points: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Thin a line for plotting, keeping each bucket's extremes.

    The samples are cut into ``max_points // 2`` consecutive buckets; each
    keeps its smallest and its largest sample in time order (and the first and
    last samples are kept), so peaks, spikes and chatter show as in the full
    series, which a plain stride could skip.

    Parameters
    ----------
    t, y : ndarray, shape (n,)
        Finite samples.
    max_points : int

    Returns
    -------
    t, y : ndarray, shape (<= max_points + 2,)
    """
    n = len(y)
    if n <= max_points:
        return t, y
    per = -(-n // (max_points // 2))             # samples per bucket (ceil)
    full = n // per * per
    yb = y[:full].reshape(-1, per)
    base = np.arange(yb.shape[0]) * per
    parts = [base + yb.argmin(axis=1), base + yb.argmax(axis=1), np.array([0, n - 1])]
    if full < n:
        parts.append(np.array([full + int(np.argmin(y[full:])), full + int(np.argmax(y[full:]))]))
    idx = np.unique(np.concatenate(parts))
    return t[idx], y[idx]


def _finite_plot(ax, t, y, label=None, **kw):
    """Plot the finite samples (min/max-decimated); return how many were left out."""
    ok = np.isfinite(y)
    n_bad = int(y.size - np.count_nonzero(ok))
    if n_bad:
        t, y = t[ok], y[ok]
    ax.plot(*decimate_minmax(t, y), label=label, **kw)
    return n_bad


class _Figures:
    """Figures drawn on the Agg canvas directly (no pyplot state, no GUI backend)."""

    def __init__(self, out_dir: Path) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self._figure, self._canvas = Figure, FigureCanvasAgg
        self.out_dir = out_dir
        self.files: list[str] = []

    def subplots(self, nrows: int = 1, ncols: int = 1, *, figsize, **kw):
        fig = self._figure(figsize=figsize)
        self._canvas(fig)
        return fig, fig.subplots(nrows, ncols, **kw)

    def finish(self, fig, name: str, dropped: int, *, left_in: float = 0.85, wspace: float = 0.3) -> None:
        """Fixed margins (inches: room for the tick labels, axis labels and the
        title) instead of ``tight_layout``, which measured every tick label in
        an extra layout pass (a third of the drawing time)."""
        if dropped:
            fig.text(0.01, 0.01, f"{dropped} non-finite samples not drawn", color="red")
        w_in, h_in = fig.get_size_inches()
        fig.subplots_adjust(left=left_in / w_in, right=1.0 - 0.15 / w_in, bottom=0.55 / h_in,
                            top=1.0 - 0.35 / h_in, hspace=0.12,
                            wspace=wspace)
        fig.savefig(self.out_dir / name, dpi=90)
        self.files.append(name)


def write_figures(out_dir: Path, sc: TdpcScenario, res: SimResult) -> list[str]:
    """PNG figures like the thesis' figures 3.5-3.16, 3.30-3.38. Returns the file names.

    Every line is drawn from at most :data:`PLOT_POINTS` samples
    (:func:`decimate_minmax`); matplotlib is imported only here.
    """
    figs = _Figures(out_dir)
    s, t = res.signals, res.t_s
    x_w = sc.wall_position_m()
    finish = figs.finish

    title = f"{sc.title or 'TDPC'} [{sc.controller}]"
    fig, axes = figs.subplots(2, 1, figsize=(9, 6), sharex=True)
    dropped = 0
    for i in range(sc.n_m):
        dropped += _finite_plot(axes[0], t, s["x_m"][i], f"x_m{i}")
    for j in range(sc.n_s):
        dropped += _finite_plot(axes[0], t, s["x_s"][j], f"x_s{j}", ls="--")
    if x_w is not None:
        axes[0].axhline(x_w, color="k", lw=0.8, ls=":", label="wall")
    axes[0].set_ylabel("position (m)")
    axes[0].legend(fontsize=7, ncol=3)
    axes[0].set_title(title)
    for i in range(sc.n_m):
        dropped += _finite_plot(axes[1], t, s["v_m"][i], f"v_m{i}")
    for j in range(sc.n_s):
        dropped += _finite_plot(axes[1], t, s["v_s"][j], f"v_s{j}", ls="--")
    axes[1].set_ylabel("velocity (m/s)")
    axes[1].set_xlabel("t (s)")
    axes[1].legend(fontsize=7, ncol=3)
    finish(fig, "positions.png", dropped)

    fig, axes = figs.subplots(2, 1, figsize=(9, 6), sharex=True)
    dropped = 0
    for i in range(sc.n_m):
        dropped += _finite_plot(axes[0], t, s["f_mc"][i], f"f_mc{i}")
        dropped += _finite_plot(axes[0], t, s["f_m"][i], f"f_m{i} (displayed)", ls="--")
    axes[0].set_ylabel("master force (N)")
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title(title)
    for j in range(sc.n_s):
        dropped += _finite_plot(axes[1], t, s["f_s"][j], f"f_s{j}")
    axes[1].set_ylabel("slave force (N)")
    axes[1].set_xlabel("t (s)")
    axes[1].legend(fontsize=7, ncol=3)
    finish(fig, "forces.png", dropped)

    n_ports = sc.n_m + sc.n_s
    fig, axes = figs.subplots(n_ports, 2, figsize=(10, 1.9 * n_ports + 1), sharex=True, squeeze=False)
    dropped = 0
    rows = [("master", i, s["p_obs_m"][i], s["diss_m"][i]) for i in range(sc.n_m)]
    rows += [("slave", j, s["p_obs_s"][j], s["diss_s"][j]) for j in range(sc.n_s)]
    for r, (kind, idx, po, diss) in enumerate(rows):
        dropped += _finite_plot(axes[r, 0], t, po)
        axes[r, 0].axhline(0.0, color="k", lw=0.5)
        axes[r, 0].set_ylabel(f"{kind} {idx}\nP_obs (W)", fontsize=8)
        dropped += _finite_plot(axes[r, 1], t, diss, color="C3")
        axes[r, 1].set_ylabel("dissipated (J)", fontsize=8)
    axes[0, 0].set_title("passivity observers")
    axes[0, 1].set_title("PC dissipation (cumulative)")
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    finish(fig, "observers.png", dropped, left_in=1.0)

    fig, ax = figs.subplots(figsize=(9, 3.5))
    dropped = 0
    for j in range(sc.n_s):
        dropped += _finite_plot(ax, t, s["f_e"][j], f"f_e{j}")
    ax.set_ylabel("contact force (N)")
    ax.set_xlabel("t (s)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    finish(fig, "contact.png", dropped)

    fig, axes = figs.subplots(2, 1, figsize=(9, 5), sharex=True)
    dropped = _finite_plot(axes[0], t, s["energy_j"], "E(t)")
    axes[0].axhline(0.0, color="k", lw=0.5)
    axes[0].set_ylabel("channel energy (J)")
    axes[0].set_title(title)
    dropped += _finite_plot(axes[1], t, s["delay_fwd_s"], "T_m (forward)")
    dropped += _finite_plot(axes[1], t, s["delay_bwd_s"], "T_s (backward)")
    axes[1].set_ylabel("delay (s)")
    axes[1].set_xlabel("t (s)")
    axes[1].legend(fontsize=7)
    finish(fig, "energy.png", dropped)
    return figs.files


def write_rrd(path: Path, sc: TdpcScenario, res: SimResult) -> None:
    """The same signals as a rerun recording (entities ``masters/i/...``, ``slaves/j/...``, ``channel/...``)."""
    s = res.signals
    series: dict[str, np.ndarray] = {}
    for key in MASTER_SIGNALS:
        for i in range(sc.n_m):
            series[f"masters/{i}/{key}"] = s[key][i]
    for key in SLAVE_SIGNALS:
        for j in range(sc.n_s):
            series[f"slaves/{j}/{key}"] = s[key][j]
    series["channel/energy_j"] = s["energy_j"]
    series["channel/power_w"] = s["power_w"]
    series["channel/delay_fwd_s"] = s["delay_fwd_s"]
    series["channel/delay_bwd_s"] = s["delay_bwd_s"]
    events = []
    if res.first_nonfinite_s is not None:
        events.append((res.first_nonfinite_s, "events", "first non-finite command (refused, zero force applied)"))
    save_rrd_series(path, "hapbridge-sim-tdpc", res.t_s, series, events=events, blueprint=rrd_blueprint(sc.n_m, sc.n_s))


def rrd_blueprint(n_m: int, n_s: int):
    """The layout of ``run.rrd``: per master and per slave its motion, forces and PO / PC,
    then the channel energy and the delays, on the ``t`` timeline (``step`` beside it)."""
    import rerun.blueprint as rrb

    views = {"masters": (("motion", ("x_m", "v_m")), ("forces", ("f_m", "f_mc", "f_pc")),
                         ("PO / PC", ("p_obs_m", "diss_m", "active_m"))),
             "slaves": (("motion", ("x_s", "v_s", "x_cmd", "v_sc", "v_pc")), ("forces", ("f_s", "f_e", "f_tent")),
                        ("PO / PC", ("p_obs_s", "diss_s", "active_s")))}
    columns = []
    for group, n in (("masters", n_m), ("slaves", n_s)):
        for i in range(n):
            base = f"/{group}/{i}"
            columns.append(rrb.Vertical(*(rrb.TimeSeriesView(origin=base, contents=[f"{base}/{k}" for k in keys],
                                                             name=f"{group[:-1]} {i}: {name}")
                                          for name, keys in views[group])))
    columns.append(rrb.Vertical(
        rrb.TimeSeriesView(origin="/channel", contents=["/channel/energy_j", "/channel/power_w"],
                           name="channel energy E(t) / power"),
        rrb.TimeSeriesView(origin="/channel", contents=["/channel/delay_fwd_s", "/channel/delay_bwd_s"],
                           name="delays (s)"),
        rrb.TextLogView(origin="/events", name="events")))
    return rrb.Blueprint(rrb.Horizontal(*columns), rrb.TimePanel(timeline="t"), collapse_panels=True)




def run_scenario(data: Mapping[str, Any], *, source: str | Path | None = None, out_dir: str | Path,
                 overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Validate, simulate, and write ``summary.json``, figures and ``run.rrd`` into ``out_dir``.

    Parameters
    ----------
    data : mapping
        The parsed scenario TOML.
    source : path, optional
        The scenario file (relative trace files are resolved next to it).
    out_dir : path
    overrides : mapping, optional
        ``duration_s``, ``controller`` (None = keep the file's), ``figures``,
        ``rrd`` (bools, default True).

    Returns
    -------
    dict
        The summary.
    """
    t_start = time.perf_counter()
    overrides = dict(overrides or {})
    sc = load_scenario(data, source=source, overrides=overrides)
    for msg in sc.warnings:
        log.warning("%s", msg)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--out", str(out), f"cannot be created ({exc.strerror})") from None
    progress = Progress(f"sim {Path(source).name if source else 'tdpc'}", sc.steps)
    res = simulate(sc, progress=progress)
    summary = summarize(sc, res)
    summary["source"] = str(source) if source is not None else None
    t_out = time.perf_counter()
    files = write_site_configs(out, site_configs(sc), sc.title)
    if overrides.get("figures", True):
        files += write_figures(out, sc, res)
    if overrides.get("rrd", True):
        write_rrd(out / "run.rrd", sc, res)
        files.append("run.rrd")
    t_end = time.perf_counter()
    summary["output_time_s"] = t_end - t_out
    summary["total_wall_time_s"] = t_end - t_start
    summary["realtime_factor_total"] = sc.duration_s / (t_end - t_start)
    summary["files"] = files
    if summary["nonfinite_values"]:
        log.error(f"non-finite values: {summary['nonfinite_values']} recorded samples, first at t = "
              f"{summary['first_nonfinite_s']} s; {res.nonfinite_commands} non-finite commands refused (zero force "
              "applied); the figures leave them out and say so")
    write_json(out / "summary.json", summary)
    return summary
