"""What a site shows in rerun: the monitor's choice, made from the record columns the
channel halves name.

A :class:`RerunLayout` says which record columns go to which entity paths,
constant reference lines, an optional 3-D scene drawn from the records, and the
shipped blueprint. :func:`for_site` makes the one of a site from its channel,
its role, its columns and its half's metadata (:data:`LAYOUTS`, keyed by
``(channel, role)``); the sink
(:class:`~hapbridge.bridge.runtime.rerun_sink.RerunSink`, in the rerun
process of :mod:`~hapbridge.bridge.runtime.rerun_feeder`) sends whatever the
layout says, the same way for every channel. The control halves
(:mod:`~hapbridge.bridge.runtime.ports`, :mod:`~hapbridge.bridge.runtime.arc`)
know nothing of rerun.

Every entity is ``/<role>/<group>/<record column>``, so a plotted line names the
column of ``records.arrow`` it comes from. TDPC: every per-port column
``name[i]`` is ``/<role>/port<i>/<name>``; ARC: the groups of
docs/arc_bridge.md, "Monitoring". The site's own series (delays, loop
lateness, safety; :data:`SITE_SERIES`) are the same on every site: a layout
starts from :func:`site_series` and places :func:`site_views` in its blueprint.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hapbridge.bridge.runtime.device_io import FSENS_VALID
from hapbridge.bridge.runtime.recorder import axes, port_column, robot_columns
from hapbridge.control.arc.estimator import THETA_E_COLUMNS


@dataclass(frozen=True)
class Series:
    """One record column sent as the scalar series ``entity``.

    A step is sent only where the value is finite, the flag column of ``valid =
    (column, value)`` has that value (a sensor flag) and the column
    ``with_finite`` is finite (``remote_age_ms``: a remote sample exists, so the
    received values are not the zeros they start from): a masked step is a gap,
    never a zero. ``scale`` multiplies the values (the entity's name says so).
    """

    entity: str
    column: str
    valid: tuple[str, float] | None = None
    with_finite: str | None = None
    scale: float = 1.0


@dataclass(frozen=True)
class Constant:
    """A reference line at ``value`` (a bound, a simulated truth); not sent when not finite."""

    entity: str
    value: float


class Scene(Protocol):
    """A picture drawn from the records, at most ``hz`` frames per second of the ``t`` timeline."""

    hz: float

    def log_static(self, rec) -> None:
        """What never changes (once, when the sink opens)."""

    def send(self, rec, t_s: np.ndarray, rows: np.ndarray, col: dict[str, int], *, step=None, wall_ns=None) -> None:
        """The frames of ``rows`` (decimated record rows, every column; ``col``: column -> index) at ``t_s``
        (and at their record rows ``step`` and wall-clock times ``wall_ns``, the sink's other timelines)."""


@dataclass(frozen=True)
class RerunLayout:
    """What a site sends to rerun (see the module docstring).

    Attributes
    ----------
    role : str
    series : sequence of Series
    constants : sequence of Constant
    scene : Scene, optional
    blueprint : callable, optional
        ``blueprint() -> rerun.blueprint.Blueprint``: the default layout of the viewer.
    """

    role: str
    series: Sequence[Series] = ()
    constants: Sequence[Constant] = ()
    scene: Scene | None = None
    blueprint: Callable[[], Any] | None = field(default=None, compare=False)


SITE_SERIES = {
    "channel/power_w": "power_w",
    "channel/energy_local_j": "energy_j",
    "delay/network_ms": "delay_net_ms",
    "delay/emulated_ms": "delay_emul_ms",
    "delay/total_ms": "delay_total_ms",
    "delay_rate/abs_dT_dt": "delay_rate",
    "loop/late_us": "late_us",
    "safety/remote_gain": "remote_gain",
    "safety/safe": "safe",
}
"""Entity path (below ``/<role>/``) -> site record column
(:data:`~hapbridge.bridge.runtime.recorder.SITE_COLUMNS`)."""


def site_series(role: str, *, channel_energy: bool = True, eps: float = math.inf) -> tuple[list[Series], list[Constant]]:
    """The site's series (the local channel power and energy where the channel has them), and
    the delay-rate bound ``eps`` as ``/<role>/delay_rate/eps`` (when finite)."""
    series = [Series(f"/{role}/{entity}", column) for entity, column in SITE_SERIES.items()
              if channel_energy or not entity.startswith("channel/")]
    return series, [Constant(f"/{role}/delay_rate/eps", float(eps))] if math.isfinite(eps) else []


def site_views(role: str, *, channel_energy: bool = True) -> list:
    """The site's views: local channel energy (where the channel has one), delays, the
    delay rate, loop lateness, safety and the safety events."""
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(origin=f"/{role}/channel", name="local channel energy / power")] if channel_energy else []
    return views + [
        rrb.TimeSeriesView(origin=f"/{role}/delay", name="delays (ms)"),
        rrb.TimeSeriesView(origin=f"/{role}/delay_rate", name="delay rate |dT/dt| and eps"),
        rrb.TimeSeriesView(origin=f"/{role}/loop", name="loop lateness (us)"),
        rrb.TimeSeriesView(origin=f"/{role}/safety", name="safety"),
        rrb.TextLogView(origin=f"/{role}/events", name="safety events"),
    ]


def two_site_blueprint(tabs: dict) -> Any:
    """The shipped blueprint: one tab per site (``tabs``: role -> that site's container,
    master first), the ``t`` timeline selected. Both sites of a session ship the same one, so
    their two ``.rrd`` files open as one recording with both tabs."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Tabs(*(tabs[r] for r in ("master", "slave") if r in tabs)),
                         rrb.TimePanel(timeline="t"), collapse_panels=True)



# --- the TDPC channel ----------------------------------------------------------------

TDPC_VIEWS = {
    "master": (("motion", ("pos_m", "vel_m_s")), ("forces", ("cmd_n", "f_m_n", "f_mc_n", "fmeas_n")),
               ("PO / PC", ("pobs_w", "diss_j", "pc_active"))),
    "slave": (("motion", ("pos_m", "vel_m_s", "v_sc_m_s", "v_pc_m_s")), ("forces", ("cmd_n", "f_s_n", "fmeas_n")),
              ("PO / PC", ("pobs_w", "diss_j", "pc_active"))),
}
"""What the shipped TDPC blueprint shows per port of each role: (view name, port columns)."""
_PORT_MASKED = {"fmeas_n": ("fsens", FSENS_VALID)}
"""Port columns sent only where another port column has a value: column -> (flag column, value)."""


def tdpc_layout(role: str, columns: Sequence[str], n_remote: int, eps: float) -> RerunLayout:
    """Every port column ``name[i]`` of ``columns`` is the series ``/<role>/port<i>/<name>``;
    the measured contact force only where its sensor flag is valid (``fsens``: 1 valid, 0 none,
    -1 missing); the delay-rate bound ``eps`` as a line beside the measured rate."""
    series, constants = site_series(role, eps=eps)
    for c in columns:
        if not c.endswith("]"):
            continue
        name, i = c[:-1].split("[")
        flag = _PORT_MASKED.get(name)
        series.append(Series(f"/{role}/port{i}/{name}", c,
                             valid=(port_column(flag[0], int(i)), flag[1]) if flag else None))
    n_ports = len({c.split("[")[1] for c in columns if c.endswith("]")})
    other = "slave" if role == "master" else "master"
    return RerunLayout(role, series, constants,
                       blueprint=functools.partial(tdpc_blueprint, {role: n_ports, other: n_remote}))


def tdpc_blueprint(ports: dict[str, int]):
    """The TDPC blueprint, ``ports`` = ``{role: number of ports}``: per site a tab with a
    column of :data:`TDPC_VIEWS` per port, then the site's views (a role with no ports has
    no tab)."""
    import rerun.blueprint as rrb

    tabs = {}
    for role, n_ports in ports.items():
        if not n_ports:
            continue
        port_views = []
        for i in range(n_ports):
            base = f"/{role}/port{i}"
            port_views.append(rrb.Vertical(*(
                rrb.TimeSeriesView(origin=base, contents=[f"{base}/{c}" for c in cols], name=f"{role} {i}: {name}")
                for name, cols in TDPC_VIEWS[role])))
        tabs[role] = rrb.Horizontal(*port_views, rrb.Vertical(*site_views(role)), name=f"{role} site")
    return two_site_blueprint(tabs)


# --- the ARC channel -------------------------------------------------------------------


def _series(role: str, group: str, columns, **kw) -> list[Series]:
    """``/<role>/<group>/<column>`` for every column."""
    return [Series(f"/{role}/{group}/{c}", c, **kw) for c in columns]


def _view(role: str, group: str, columns, name: str):
    """A time-series view of some of a group's series."""
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(origin=f"/{role}/{group}", contents=[f"/{role}/{group}/{c}" for c in columns], name=name)


def _per_axis(role: str, group: str, stems, name: str):
    """Axis 0 and axis 1 side by side: the ``<stem><axis>_<unit>`` columns of ``stems`` ((stem, unit) pairs)."""
    import rerun.blueprint as rrb

    return rrb.Horizontal(*(_view(role, group, [axes(s, u)[a] for s, u in stems], f"{name}, axis {a}")
                            for a in (0, 1)))


def _theta_views(role: str, what: str, truth: bool) -> list:
    """theta_e_hat in three views (dampings, stiffnesses, offsets), with the truth lines where known."""
    names = ("dampings B_e (N s/m)", "stiffnesses K_e (N/m)", "offsets C_e (N)")
    return [_view(role, "theta_e", [*cols, *((f"true/{c}" for c in cols) if truth else ())], f"{what} {name}")
            for name, cols in zip(names, (THETA_E_COLUMNS[0:2], THETA_E_COLUMNS[2:4], THETA_E_COLUMNS[4:6]))]


def arc_master_layout() -> RerunLayout:
    """``/master/<group>/<record column>`` (docs/arc_bridge.md "Monitoring"): position (x_md, x_m),
    operator (F_h, where the sensor flag is valid), force (F_e_hat at x_m, F_env driving the
    target, the received F_e), command (u_m, applied), theta_e (received, and the state bits),
    model (theta_m_hat), law (robust gain, s_m), remote (received x_o); the received values
    only once a remote sample exists (before it they are the zeros they start from)."""
    r = "master"
    series, constants = site_series(r, channel_energy=False)   # ARC has no channel power
    rx = {"with_finite": "remote_age_ms"}
    series += _series(r, "position", (*axes("x_md", "m"), *axes("x_m", "m")))
    series += _series(r, "operator", axes("f_h", "n"), valid=("fsens", FSENS_VALID))
    series += _series(r, "force", (*axes("f_hat", "n"), *axes("f_env", "n")))
    series += _series(r, "force", axes("f_recv", "n"), **rx)
    series += _series(r, "command", (*axes("u_m", "n"), *axes("cmd", "n")))
    series += _series(r, "theta_e", (*THETA_E_COLUMNS, "estimator_state"), **rx)
    series += _series(r, "model", ("theta_m0", "theta_m1", "theta_m2", "theta_m3"))
    series += _series(r, "law", ("robust_gain_ns_per_m", *axes("s_m", "m_s")))
    series += _series(r, "remote", axes("x_o_recv", "m"), **rx)
    series += _series(r, "safety", ("dev_gain", "slew_limited", "fsens"))
    return RerunLayout(r, series, constants, blueprint=arc_blueprint)


def arc_slave_layout(meta: dict) -> RerunLayout:
    """``/slave/<group>/<record column>`` (docs/arc_bridge.md "Monitoring"): force (F_e measured),
    theta_e (the estimate; ``theta_e/true/*`` the simulated truth of ``meta``), object (x_o,
    x_od, and ``k_m_x_in*`` / ``k_m_x_recv*``: the reference input and the received position
    times k_m, in object units), estimator (state bits, lambda_max(Gamma_e), ``zeta_M``), law
    (u_s, theta_o_hat, largest torque), grasp (internal force, drift), safety (plant gain);
    the 3-D scene below ``/slave/world`` at 25 frames per second."""
    r, k_m = "slave", meta["k_m"]
    series, constants = site_series(r, channel_energy=False)   # ARC has no channel power
    series += _series(r, "force", axes("f_e", "n"))
    series += _series(r, "theta_e", THETA_E_COLUMNS)
    constants += [Constant(f"/{r}/theta_e/true/{c}", v) for c, v in zip(THETA_E_COLUMNS, meta["theta_e_true"])]
    series += _series(r, "object", (*axes("x_o", "m"), *axes("x_od", "m")))
    series += [Series(f"/{r}/object/k_m_{c}", c, scale=k_m) for c in axes("x_in", "m")]
    series += [Series(f"/{r}/object/k_m_{c}", c, scale=k_m, with_finite="remote_age_ms") for c in axes("x_recv", "m")]
    series += _series(r, "estimator", ("estimator_state", "gamma_max"))
    constants.append(Constant(f"/{r}/estimator/zeta_M", meta["covariance_bound"]))
    series += _series(r, "law", (*axes("u_s", "n"), "theta_o0", "theta_o1", "theta_o2", "theta_o3", "tau_max_nm"))
    series += _series(r, "grasp", ("internal_force_n", "grasp_drift_m"))
    series += _series(r, "safety", ("plant_gain",))
    return RerunLayout(r, series, constants, blueprint=arc_blueprint,
                       scene=TeamScene(meta["n_robots"], meta["task_axes"], meta["link1_length_m"]))


def arc_blueprint():
    """The ARC blueprint (the same on both sites): the master site's tab and the slave site's."""
    return two_site_blueprint({"master": arc_master_tab(), "slave": arc_slave_tab()})


def arc_master_tab():
    """The master site's tab: motion and forces, what the slave site sent, the site's views
    (the same on both sites: the slave does not know the master's model)."""
    import rerun.blueprint as rrb

    r = "master"
    model = "planar arm m1, m2 (kg), I1, I2 (kg m^2) / cartesian m1, m2 (kg), g1, g2 (N)"
    motion = rrb.Vertical(
        _per_axis(r, "position", (("x_md", "m"), ("x_m", "m")), "target x_md (7.40) vs master x_m (m)"),
        _per_axis(r, "force", (("f_hat", "n"), ("f_env", "n"), ("f_recv", "n")),
                  "F_e_hat at x_m, F_env driving the target vs received F_e (N)"),
        _view(r, "operator", axes("f_h", "n"), "operator force F_h (N)"),
        _view(r, "command", (*axes("u_m", "n"), *axes("cmd", "n")), "master law u_m and applied command (N)"))
    remote = rrb.Vertical(
        *_theta_views(r, "received theta_e_hat:", truth=False),
        _view(r, "theta_e", ("estimator_state",), "received estimator state bits"),
        _view(r, "model", ("theta_m0", "theta_m1", "theta_m2", "theta_m3"), f"master model theta_m_hat: {model}"),
        rrb.Tabs(_view(r, "law", ("robust_gain_ns_per_m",), "robust gain (N s/m)"),
                 _view(r, "law", axes("s_m", "m_s"), "master law s_m (m/s)")),
        _view(r, "remote", axes("x_o_recv", "m"), "received object position x_o (m)"))
    return rrb.Horizontal(motion, remote, rrb.Vertical(*site_views(r, channel_energy=False)),
                          column_shares=[3, 2, 2], name="master site")


def arc_slave_tab():
    """The slave site's tab: the 3-D scene and F_e, the object and the estimator, the laws, the site's views."""
    import rerun.blueprint as rrb

    r = "slave"
    world = rrb.Vertical(rrb.Spatial3DView(origin=f"/{r}/world", name="team, object, grasp and environment forces"),
                         _view(r, "force", axes("f_e", "n"), "F_e measured (N)"), row_shares=[3, 1])
    estimates = rrb.Vertical(
        _per_axis(r, "object", (("x_o", "m"), ("x_od", "m"), ("k_m_x_in", "m"), ("k_m_x_recv", "m")),
                  "object x_o, x_od = H_r[k_m x_in], k_m x_in, k_m x_recv (m)"),
        *_theta_views(r, "theta_e_hat vs truth:", truth=True),
        _view(r, "estimator", ("estimator_state",),
              "state bits: 1 Gamma_e frozen, 2 forgetting capped, 4 reference held, 8 speed limited"),
        _view(r, "estimator", ("gamma_max", "zeta_M"), "lambda_max(Gamma_e) and its bound zeta_M"))
    laws = rrb.Vertical(
        _view(r, "law", axes("u_s", "n"), "object law u_s (N)"),
        _view(r, "law", ("tau_max_nm",), "largest |tau| (N m)"),
        rrb.Tabs(_view(r, "law", ("theta_o0", "theta_o1", "theta_o2", "theta_o3"),
                       "object theta_o_hat: m_S0, m_S1 (kg), g_S0, g_S1 (N)"),
                 _view(r, "grasp", ("internal_force_n",), "internal force (N, every 10th step)"),
                 _view(r, "grasp", ("grasp_drift_m",), "grasp drift (m)")),
        *site_views(r, channel_energy=False))
    return rrb.Horizontal(world, estimates, laws, column_shares=[3, 3, 2], name="slave site")


class TeamScene:
    """The ARC slave site's 3-D scene from its record rows (:mod:`~hapbridge.sim_devices.mobile.scene`),
    below ``/slave/world``, at most :attr:`hz` frames per second; drawn by the rerun process."""

    hz = 25.0
    root = "/slave/world"

    def __init__(self, n_robots: int, task_axes, link1_length_m: float) -> None:
        self.n = n_robots
        self.task_axes = tuple(task_axes)
        self.link1_length_m = float(link1_length_m)
        self._robot = robot_columns(n_robots)

    def log_static(self, rec) -> None:
        from hapbridge.sim_devices.mobile import scene

        scene.log_static(rec, self.root, self.n)

    def send(self, rec, t_s: np.ndarray, rows: np.ndarray, col: dict[str, int], *, step=None, wall_ns=None) -> None:
        from hapbridge.sim_devices.mobile import scene

        k, n, rc = rows.shape[0], self.n, self._robot

        def take(names, shape):
            return rows[:, [col[c] for c in names]].reshape(shape)

        scene.send_frames(rec, self.root, t_s, q=take(rc["q"], (k, n, 5)), ee_m=take(rc["ee"], (k, n, 3)),
                          object_pose=take(("obj_x_m", "obj_y_m", "obj_z_m", "obj_psi_rad"), (k, 4)),
                          grasp_force_n=take(rc["fgrasp"], (k, n, 3)), f_e_n=take(axes("f_e", "n"), (k, 2)),
                          task_axes=self.task_axes, link1_length_m=self.link1_length_m, step=step, wall_ns=wall_ns)


LAYOUTS: dict[tuple[str, str], Callable[..., RerunLayout]] = {
    ("tdpc", "master"): lambda site: tdpc_layout("master", site.half.columns, site.half.n_remote,
                                                 site.cfg.controller.eps),
    ("tdpc", "slave"): lambda site: tdpc_layout("slave", site.half.columns, site.half.n_remote,
                                                site.cfg.controller.eps),
    ("arc", "master"): lambda site: arc_master_layout(),
    ("arc", "slave"): lambda site: arc_slave_layout(site.half.meta),
}
"""``(channel, role)`` -> what a site of that channel and role shows."""


def for_site(site) -> RerunLayout:
    """The layout of a :class:`~hapbridge.bridge.runtime.site.Site` (see :data:`LAYOUTS`)."""
    return LAYOUTS[site.cfg.channel, site.role](site)
