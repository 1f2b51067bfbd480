"""Chapter-3 scenario runner: n masters x m slaves under switching TDPC.

``hapbridge sim SCENARIO.toml --out DIR`` dispatches here for ``kind = "tdpc"``
(the default). Every port runs in one process on virtual time:

- plants: :class:`~hapbridge.sim_devices.point_mass.PointMassPlant`, the
  point-mass double's semi-implicit Euler map with ``plant_substeps`` sub-steps
  per control period (a 30 kN/m wall on 0.1-0.5 kg needs them: omega*dt ~ 0.25-0.55
  at 1 kHz); masters are driven by the spring-damper operator, slaves touch
  the environment;
- channel: :class:`~hapbridge.control.tdpc.Channel` (weights (3.30), (3.31),
  observers, PCs, slave PD, energy);
- velocities: the plant's, or (``velocity_filter_rad_per_s > 0`` in
  ``[masters]`` / ``[slaves]``) differentiated positions through a first-order
  low-pass, as in the thesis' experiments; the ports, and so the channel
  energy, see the filtered velocity;
- delays: sample-accurate delay lines indexed by the receiver,
  ``x(t - T(t))`` linearly interpolated between the 1 kHz samples
  (:func:`~hapbridge.offline.delay_lines.delay_lookup_indices`, the vectorised form
  of :class:`~hapbridge.offline.delay_lines.DelayLine`). At step k the receiver sees
  the senders' samples up to k-1, so the effective delay is at least one
  control period (a zero delay in a file means one sample); before the history
  starts the first sample is held.

Order within control step k (time ``t_k = k dt``): read every plant state;
look up the delayed master velocities and slave forces; step the channel;
store the new samples; apply ``-f_m`` to the masters and ``+f_s`` to the slaves
for the next period (zero-order hold). A non-finite command is refused the
way the device interface refuses it: that device gets zero force for the
period and the event is counted (``nonfinite_values``) and reported on stderr.

Outputs in ``--out DIR``: ``summary.json``, PNG figures like the thesis'
(positions, forces, each port's PO and dissipation, contact forces, channel
energy, delays) and ``run.rrd`` (the same signals, batched ``send_columns``).

Timing in ``summary.json`` (wall-clock seconds of this process):
``wall_time_s`` and ``realtime_factor`` (= ``duration_s / wall_time_s``)
cover the simulation loop ONLY; ``output_time_s`` is the figures and
``run.rrd``; ``total_wall_time_s`` and ``realtime_factor_total`` cover the
whole :func:`run_scenario` call (validation, set-up, loop, post-processing,
summary, outputs), everything except writing ``summary.json`` itself and the
interpreter's start-up and imports.

Scenario keys (``version = 1``; unknown keys are refused, by name; the
``[controller]`` and ``[delay.*]`` tables use the names of a site config)::

    kind = "tdpc"                    # optional (the default runner)
    title = "..."                    # optional, shown in figures and the summary
    [run]      duration_s, dt_s (0.001), plant_substeps (10)
    [controller]  mode ("none" | "switching" | "conventional"),
               b_ns_per_m (scalar, or n_m + n_s values: masters first),
               eps (delay-rate bound, 0 <= eps < 2; must be >= each delay's rate
               bound when PCs are on), weights_condition ("per-port" | "aggregate"),
               alpha_v (n_s rows x n_m columns), alpha_f (n_m rows x n_s columns),
               p_n_per_m, d_ns_per_m (slave PD: a number or n_s numbers)
    [delay.forward] / [delay.backward]   see hapbridge.bridge.delay
    [masters]  count, mass_kg, friction_ns_per_m (0), initial_position_m (0),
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

import contextlib
import gc
import logging
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hapbridge.bridge.delay import DelayProfile, profile_from_table
from hapbridge.control import tdpc
from hapbridge.control.filters import DifferentiatingLowPass
from hapbridge.errors import ConfigError
from hapbridge.offline.delay_lines import delay_lookup_indices
from hapbridge.offline.progress import Progress
from hapbridge.offline.recording import save_rrd_series
from hapbridge.outputs import write_json
from hapbridge.sim_devices.models import make_environment, make_operator
from hapbridge.sim_devices.point_mass import PointMassPlant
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

    run = root.table("run")
    duration = run.number("duration_s", positive=True)
    if overrides.get("duration_s") is not None:
        duration = check_number("--duration", overrides["duration_s"], positive=True)
    run.refuse_old("control_dt_s", "run.dt_s")
    dt = run.number("dt_s", 0.001, positive=True, le=0.1)
    substeps = run.integer("plant_substeps", 10, minimum=1, maximum=1000)
    if duration / dt > 5e7:
        raise ConfigError("run.duration_s", duration, f"gives {duration / dt:.3g} steps; the limit is 5e7")
    if round(duration / dt) < 1:
        raise ConfigError("--duration" if overrides.get("duration_s") is not None else "run.duration_s", duration,
                          f"is shorter than one control step (dt_s = {dt} s)")
    run.reject_unknown()

    masters = root.table("masters")
    n_m = masters.integer("count", minimum=1, maximum=MAX_PORTS)
    slaves = root.table("slaves")
    n_s = slaves.integer("count", minimum=1, maximum=MAX_PORTS)

    ch = root.table("controller")
    if isinstance(ch.data.get("mode"), str) and ch.data["mode"] in OLD_MODE_NAMES:
        raise ConfigError(ch.key("mode"), ch.data["mode"], f"is no longer read; use \"{OLD_MODE_NAMES[ch.data['mode']]}\"")
    controller = ch.string("mode", "switching", choices=list(MODES))
    if overrides.get("controller") is not None:
        controller = overrides["controller"]
        if controller not in MODES:
            hint = f" (now \"{OLD_MODE_NAMES[controller]}\")" if controller in OLD_MODE_NAMES else ""
            raise ConfigError("--controller", controller, f"must be one of {list(MODES)}{hint}")
    b_raw = ch.raw("b_ns_per_m", 2.5)
    if isinstance(b_raw, (list, tuple)):
        if len(b_raw) != n_m + n_s:
            raise ConfigError("controller.b_ns_per_m", b_raw,
                              f"must be a number or a list of {n_m + n_s} numbers (masters first, then slaves)")
        b_all = [check_number("controller.b_ns_per_m", b, positive=True) for b in b_raw]
    else:
        b_all = [check_number("controller.b_ns_per_m", b_raw, positive=True)] * (n_m + n_s)
    b_m, b_s = tuple(b_all[:n_m]), tuple(b_all[n_m:])
    ch.refuse_old("delay_rate_bound", "controller.eps")
    ch.refuse_old("accept_aggregate", 'controller.weights_condition = "aggregate"')
    eps = ch.number("eps", 0.0, nonneg=True)
    if eps >= 2.0:
        raise ConfigError("controller.eps", eps,
                          "must be < 2: with eps >= 2 both observers are negative for any nonzero signal "
                          "and the passivity controllers never switch off")
    condition = ch.string("weights_condition", "per-port", choices=WEIGHT_CONDITIONS)
    alpha_v = ch.matrix("alpha_v", n_s, n_m, what="n_slaves rows x n_masters columns")
    alpha_f = ch.matrix("alpha_f", n_m, n_s, what="n_masters rows x n_slaves columns")
    for name, a in (("alpha_v", alpha_v), ("alpha_f", alpha_f)):
        if (a < 0).any():
            raise ConfigError(f"controller.{name}", a.tolist(), "weights must be >= 0")
    kp = tuple(ch.per_item("p_n_per_m", n_s, 370.0, nonneg=True))
    kd = tuple(ch.per_item("d_ns_per_m", n_s, 2.5, nonneg=True))
    ch.reject_unknown()
    delay_t = root.table("delay")
    fwd = profile_from_table(delay_t.table("forward"), base_dir=base_dir)
    bwd = profile_from_table(delay_t.table("backward"), base_dir=base_dir)
    delay_t.reject_unknown()

    warnings: list[str] = []
    if controller != "none":
        for name, prof in (("forward", fwd), ("backward", bwd)):
            if prof.max_rate() > eps + 1e-12:
                raise ConfigError("controller.eps", eps,
                                  f"must be >= the {name} delay's rate bound {prof.max_rate():.4g} "
                                  "(observers (3.39)/(3.40) need eps >= |dT/dt|)")
    check = tdpc.check_weights(alpha_v, alpha_f, b_m, b_s)
    warning = check.enforce(condition)
    if warning:
        warnings.append(warning)

    mass_m = tuple(masters.per_item("mass_kg", n_m, 0.1, positive=True))
    fric_m = tuple(masters.per_item("friction_ns_per_m", n_m, 0.0, nonneg=True))
    x0_m = tuple(masters.per_item("initial_position_m", n_m, 0.0))
    op_raw = masters.raw("operator", required=True)
    op_cfgs = op_raw if isinstance(op_raw, list) else [op_raw] * n_m
    if len(op_cfgs) != n_m:
        raise ConfigError("masters.operator", op_raw, f"must be one table or a list of {n_m} tables")
    operators = tuple(make_operator(c, base_dir=base_dir, key="masters.operator") for c in op_cfgs)
    filter_m = masters.number("velocity_filter_rad_per_s", 0.0, nonneg=True)
    masters.reject_unknown()

    mass_s = tuple(slaves.per_item("mass_kg", n_s, 0.1, positive=True))
    fric_s = tuple(slaves.per_item("friction_ns_per_m", n_s, 0.0, nonneg=True))
    x0_s = tuple(slaves.per_item("initial_position_m", n_s, 0.0))
    slaves.refuse_old("controller", "controller.p_n_per_m and controller.d_ns_per_m")
    filter_s = slaves.number("velocity_filter_rad_per_s", 0.0, nonneg=True)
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
        n_m=n_m, n_s=n_s, duration_s=duration, dt_s=dt, substeps=substeps, controller=controller,
        b_m=b_m, b_s=b_s, eps=eps, weights_condition=condition, alpha_v=alpha_v, alpha_f=alpha_f,
        delay_fwd=fwd, delay_bwd=bwd, mass_m=mass_m, mass_s=mass_s, friction_m=fric_m, friction_s=fric_s,
        x0_m=x0_m, x0_s=x0_s, operators=operators, environment_cfg=env_cfg, kp=kp, kd=kd, weights=check,
        filter_m=filter_m, filter_s=filter_s,
        title=title, warnings=tuple(warnings),
    )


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


MASTER_SIGNALS = ("x_m", "v_m", "f_m", "f_mc", "f_pc", "p_obs_m", "active_m", "diss_m")
SLAVE_SIGNALS = ("x_s", "v_s", "f_s", "v_sc", "v_pc", "x_cmd", "p_obs_s", "active_s", "diss_s", "f_e", "f_tent")
# recorded in the loop (see _record_layout); the rest are derived afterwards from them:
#   f_m = f_mc + f_pc, diss = cumulative sum of v_m f_pc dt (resp. v_pc f_s dt),
#   f_tent = f_s + K_d v_pc (exact in every mode: switching f_s = f_tent/(1 + K_d/b)
#   with v_pc = f_s/b; conventional f_s = f_tent - K_d v_pc; none v_pc = 0), f_e from x_s, v_s,
#   active_m = (p_obs_m < 0) when there are PCs (exactly the ports' switching rule).


def _record_layout(n_m: int, n_s: int) -> list[tuple[str, int]]:
    """The per-step record row of :func:`simulate`: (signal, width) in order.

    ``x`` and ``v`` are every plant position / port velocity (masters, then
    slaves); the flags are stored as 0.0 / 1.0; ``active_m`` is not stored
    (a master PC acts exactly when its observer is negative).
    """
    return ([("x", n_m + n_s), ("v", n_m + n_s), ("f_mc", n_m), ("f_pc", n_m), ("p_obs_m", n_m)]
            + [(key, n_s) for key in ("f_s", "v_sc", "v_pc", "x_cmd", "p_obs_s", "active_s")]
            + [("energy_j", 1), ("power_w", 1)])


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


@contextlib.contextmanager
def _gc_paused():
    """Pause CPython's cyclic garbage collector; restore its state on exit."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def simulate(sc: TdpcScenario, *, progress: Progress | None = None) -> SimResult:
    """Run the scenario on virtual time and record every signal.

    Parameters
    ----------
    sc : TdpcScenario
    progress : Progress, optional

    Returns
    -------
    SimResult
    """
    n_m, n_s, dt = sc.n_m, sc.n_s, sc.dt_s
    steps = sc.steps
    layout = _record_layout(n_m, n_s)
    width = sum(n for _, n in layout)
    # peak memory, measured: the record and its transposed copy (16 B per value)
    # plus ~300 B per step of delay history, lookups and operator references
    need = steps * (16 * width + 300)
    avail = _available_memory_bytes()
    if avail is not None and need > avail:
        raise ConfigError("run.duration_s", sc.duration_s,
                          f"needs about {need / 2**30:.1f} GiB for {steps} steps; "
                          f"{avail / 2**30:.1f} GiB are available")
    t = np.arange(steps) * dt
    walls = [make_environment(sc.environment_cfg) for _ in range(n_s)]
    plant = PointMassPlant(list(sc.mass_m) + list(sc.mass_s), list(sc.operators) + walls, dt, sc.substeps,
                           friction_ns_per_m=list(sc.friction_m) + list(sc.friction_s),
                           x0_m=list(sc.x0_m) + list(sc.x0_s), horizon_steps=steps)
    ch = tdpc.Channel(sc.alpha_v, sc.alpha_f, sc.b_m, sc.b_s, eps=sc.eps, mode=sc.controller,
                      p_n_per_m=sc.kp, d_ns_per_m=sc.kd)
    ch.reset(sc.x0_s)
    delay_fwd = sc.delay_fwd.values(t)
    delay_bwd = sc.delay_bwd.values(t)
    fi0_a, fw_a = delay_lookup_indices(t, delay_fwd, dt)
    bi0, bw = delay_lookup_indices(t, delay_bwd, dt)
    fi0, fw, bi0, bw = fi0_a.tolist(), fw_a.tolist(), bi0.tolist(), bw.tolist()
    # What was sent: one list per step (the senders' samples), indexed by the
    # receivers' delay lookups.
    h_vm: list[list[float]] = []
    h_fs: list[list[float]] = []
    # What is recorded: one row of doubles per step (layout: _record_layout),
    # packed in place into a preallocated buffer (one C call per step; no
    # float objects kept alive) and viewed as an array at the end.
    try:
        buf = bytearray(8 * width * steps)
    except MemoryError:
        raise ConfigError("run.duration_s", sc.duration_s,
                          f"needs a {8 * width * steps / 2**30:.1f} GiB record ({steps} steps x {width} values); "
                          "more than this machine can allocate") from None
    pack = struct.Struct(f"{width}d").pack_into
    row_bytes = 8 * width
    off = 0
    # the scalar channel updates these lists in place (reset() made them), so
    # they are bound once instead of looked up as attributes every step
    c_fmc, c_fpc, c_pm = ch.f_mc, ch.f_pc, ch.p_obs_m
    c_vsc, c_vpc, c_xc, c_ps, c_as = ch.v_sc, ch.v_pc, ch.x_cmd, ch.p_obs_s, ch.active_s
    xs_all, vs_all = plant.x, plant.v
    nonfinite = 0
    first_bad = None
    isfinite = math.isfinite
    zero_m = [0.0] * n_m
    zero_s = [0.0] * n_s
    step_channel = ch.step
    step_plant = plant.step
    filt_m = [DifferentiatingLowPass(sc.filter_m, dt).step for _ in range(n_m)] if sc.filter_m > 0 else None
    filt_s = [DifferentiatingLowPass(sc.filter_s, dt).step for _ in range(n_s)] if sc.filter_s > 0 else None
    plant_v = filt_m is None and filt_s is None     # the ports see the plant's velocities
    # Nothing in the loop forms reference cycles; the cyclic collector is paused
    # for it (the delay history adds two small lists per step, which it would
    # rescan again and again; a collection in the middle of a run is pure jitter).
    with _gc_paused():
        t0 = time.perf_counter()
        for k in range(steps):
            x_s = xs_all[n_m:]
            v_m = vs_all[:n_m] if filt_m is None else [f(x) for f, x in zip(filt_m, xs_all[:n_m])]
            v_s = vs_all[n_m:] if filt_s is None else [f(x) for f, x in zip(filt_s, x_s)]
            if k:
                i0, w = fi0[k], fw[k]
                if w == 0.0:
                    vd = h_vm[i0]
                else:
                    vd = [a + w * (b - a) for a, b in zip(h_vm[i0], h_vm[i0 + 1])]
                i0, w = bi0[k], bw[k]
                if w == 0.0:
                    fd = h_fs[i0]
                else:
                    fd = [a + w * (b - a) for a, b in zip(h_fs[i0], h_fs[i0 + 1])]
            else:
                vd, fd = zero_m, zero_s        # nothing has arrived yet
            f_m, f_s = step_channel(v_m, fd, x_s, v_s, vd, dt)
            h_vm.append(v_m)                   # a fresh list every step
            h_fs.append(f_s[:])                # the channel reuses its list
            u = [-f for f in f_m] + f_s
            if not isfinite(sum(u)):
                # refused like HapticDevice.command_force refuses it: zero force this period
                for idx, f in enumerate(u):
                    if not isfinite(f):
                        u[idx] = 0.0
                        nonfinite += 1
                if first_bad is None:
                    first_bad = k * dt
            if plant_v:
                pack(buf, off, *xs_all, *vs_all, *c_fmc, *c_fpc, *c_pm, *f_s, *c_vsc, *c_vpc, *c_xc, *c_ps, *c_as,
                     ch.energy_j, ch.power_w)
            else:
                pack(buf, off, *xs_all, *v_m, *v_s, *c_fmc, *c_fpc, *c_pm, *f_s, *c_vsc, *c_vpc, *c_xc, *c_ps,
                     *c_as, ch.energy_j, ch.power_w)
            off += row_bytes
            step_plant(u)
            if progress is not None and not k % 1000:
                progress.update(k)
        wall_time = time.perf_counter() - t0
        # freed here, by reference counting: the ~2 lists per step would
        # otherwise count toward a cyclic collection once the collector is back
        del h_vm, h_fs
    if progress is not None:
        progress.update(steps)
        progress.close()
    # one transposing copy; every signal is then a C-contiguous view of it
    cols = np.frombuffer(buf, dtype=float).reshape(steps, width).T.copy()
    del buf
    signals: dict[str, np.ndarray] = {}
    col = 0
    for key, n in layout:
        block = cols[col:col + n]
        col += n
        if key == "x":
            signals["x_m"], signals["x_s"] = block[:n_m], block[n_m:]
        elif key == "v":
            signals["v_m"], signals["v_s"] = block[:n_m], block[n_m:]
        elif key in ("energy_j", "power_w"):
            signals[key] = block[0]
        else:
            signals[key] = block                     # (n, steps)
    # a master PC acts exactly when its observer is negative (and there is a PC)
    pcs_on = sc.controller != "none"
    signals["active_m"] = ((signals["p_obs_m"] < 0.0) & pcs_on).astype(float)
    with np.errstate(all="ignore"):
        signals["f_m"] = signals["f_mc"] + signals["f_pc"]
        signals["diss_m"] = np.cumsum(signals["v_m"] * signals["f_pc"], axis=1) * dt
        signals["diss_s"] = np.cumsum(signals["v_pc"] * signals["f_s"], axis=1) * dt
        signals["f_tent"] = signals["f_s"] + np.asarray(sc.kd)[:, None] * signals["v_pc"]
    with np.errstate(all="ignore"):
        signals["f_e"] = np.vstack([_contact_force(w, signals["x_s"][j], signals["v_s"][j])
                                    for j, w in enumerate(walls)])
    signals["delay_fwd_s"] = delay_fwd
    signals["delay_bwd_s"] = delay_bwd
    # the master position as seen by slave j through the forward delay (for tracking)
    xm = signals["x_m"]
    i1 = np.minimum(fi0_a + 1, steps - 1)
    with np.errstate(all="ignore"):
        xm_del = xm[:, fi0_a] * (1 - fw_a) + xm[:, i1] * fw_a
        signals["x_ref_s"] = sc.alpha_v @ xm_del
    return SimResult(t_s=t, signals=signals, steps=steps, wall_time_s=wall_time, nonfinite_commands=nonfinite,
                     substep_loops=plant.substep_loops, first_nonfinite_s=first_bad)


def _contact_force(env, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``f_e`` of a wall (3.29) over recorded samples (vectorised ``Wall.normal_force``)."""
    if not hasattr(env, "normal_force"):
        return np.zeros_like(x)
    pen = x - env.x_w
    f = env.k * pen + env.b * v
    return np.where((pen > 0.0) & (f > 0.0), f, 0.0)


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
                  "interpolation": "linear between control samples; at least one sample of delay"},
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
    files = []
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
