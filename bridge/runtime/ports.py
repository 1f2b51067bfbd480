"""A site's half of the channel: the ports it owns and what it sends.

The switching TDPC of ``docs/tdpc.md`` split across two sites: the master
site holds the master ports (3.39), (3.42), the slave site the slave ports
(3.40), (3.43) with their PD slave controllers. Per period, with ``g`` the
safety supervisor's remote gain::

    master i: f_mc,i = g * sum_j alpha_f[i][j] f_s,j(t - T_s)  -> f_m,i = MasterPort.step
              channel-axis command -f_m,i, sends v_m,i
    slave j:  v_sc,j = g * sum_i alpha_v[j][i] v_m,i(t - T_m)  -> f_s,j = SlavePort.step
              channel-axis command +f_s,j, sends f_s,j

Local channel power (3.26): master site ``sum_i v_m,i f_m,i``, slave site
``-sum_j v_s,j f_s,j`` with ``v_s = v_sc - v_pc``; the audit adds both sites'
integrals into E(t).

The channel-half interface (what :class:`~hapbridge.bridge.runtime.site.Site`
calls, the same for the ARC halves of :mod:`hapbridge.bridge.runtime.arc`), one
period at a time:

- ``read(now_ns)`` -- read every local device (or plant);
- ``compute(remote, g, dt_s)`` -- every law, with the newest remote values and
  the supervisor's remote gain ``g``;
- ``write(now_ns)`` -- command every device;
- ``record(row, k, remote)`` -- write this period's values into the record
  row from column ``k`` on, in :attr:`columns` order;
- ``zero()`` -- zero force on every active device (last resort of a stop).

- ``rerun_layout()`` -- what the monitor sends to rerun and the shipped
  blueprint (:mod:`~hapbridge.bridge.runtime.rerun_layout`; called off the loop).

Attributes: ``n_ports`` (local ports, the supervisor's), ``n_remote``
(values per remote sample), ``sent`` (this period's values to send),
``send_ok`` (whether to send them), ``power_w`` (local channel power, NaN
where the channel defines none), ``columns`` (the full record column names,
units in every name, never changing unit with the role), ``parameter``
(the channel parameter of the HELLO) and ``meta`` (what the records' metadata
adds).

A TDPC half has ``n_ports`` local ports and expects ``n_remote`` values per
remote sample; :meth:`TdpcMasterHalf.port_law` is one port's law for one
period and returns the channel-axis command, :meth:`TdpcMasterHalf.hold` a
port whose device is faulted (its reading is never used).
"""

from __future__ import annotations

import math

from hapbridge.bridge.config import ControllerConfig
from hapbridge.bridge.runtime.device_io import FSENS_VALID, DeviceIO
from hapbridge.bridge.runtime.recorder import DEVICE_COLUMNS, port_column
from hapbridge.bridge.runtime.rerun_layout import RerunLayout, Series, site_series, site_views, two_site_blueprint
from hapbridge.control import tdpc

NAN = math.nan
_PORT_MASKED = {"fmeas_n": ("fsens", FSENS_VALID)}
"""Port columns sent to rerun only where another port column has a value: column -> (flag column, value)."""


class _TdpcPorts:
    """The read / compute / write / record of the channel-half interface for one
    device per port (see the module docstring); a subclass gives each port's law."""

    send_ok = True
    parameter = 0.0
    meta: dict = {}

    def attach(self, io: list[DeviceIO]) -> None:
        """The ports' devices, in port order."""
        self.io = io
        self.columns = [port_column(c, i) for i in range(self.n_ports) for c in (*DEVICE_COLUMNS, *self.port_columns)]

    def read(self, now_ns: int) -> None:
        for i, d in enumerate(self.io):
            if d.read(now_ns):
                self.restart(i, d.x_m)

    def compute(self, remote: list, g: float, dt_s: float) -> None:
        self.power_w = 0.0
        for i, d in enumerate(self.io):
            if d.usable:
                d.set_command(self.port_law(i, d.x_m, d.v_m_s, remote, g, dt_s))
            else:
                self.hold(i)
                d.set_faulted()

    def write(self, now_ns: int) -> None:
        for d in self.io:
            d.write(now_ns)

    def record(self, row: list, k: int, remote: list) -> None:
        for d, values in zip(self.io, self.values):
            row[k:k + 7] = (d.x_m, d.v_m_s, d.applied_n, d.dev_gain, d.slew_limited, d.fmeas_n, d.fsens)
            k += 7
            n_v = len(values)
            row[k:k + n_v] = values
            k += n_v

    def zero(self) -> None:
        for d in self.io:
            d.zero()

    def rerun_layout(self) -> RerunLayout:
        """Every column ``name[i]`` is the series ``/<role>/port<i>/<name>``; the measured
        contact force only where its sensor flag is valid (``fsens``: 1 valid, 0 none, -1
        missing); the delay-rate bound ``eps`` as a line beside the measured rate."""
        role = self.role
        series, constants = site_series(role, eps=self.eps)
        for i in range(self.n_ports):
            for name in (*DEVICE_COLUMNS, *self.port_columns):
                flag = _PORT_MASKED.get(name)
                series.append(Series(f"/{role}/port{i}/{name}", port_column(name, i),
                                     valid=(port_column(flag[0], i), flag[1]) if flag else None))
        return RerunLayout(role, series, constants, blueprint=self.rerun_blueprint)

    def rerun_blueprint(self):
        """One tab per site: this site's ports and the remote site's (:func:`tdpc_blueprint`)."""
        other = "slave" if self.role == "master" else "master"
        return tdpc_blueprint({self.role: self.n_ports, other: self.n_remote})


class TdpcMasterHalf(_TdpcPorts):
    """The master ports of the master site.

    Parameters
    ----------
    ctrl : ControllerConfig
    n_ports : int
        Local masters.

    Attributes
    ----------
    sent : list of float, shape (n_ports,)
        What goes to the slave site this period: ``v_m,i`` (m/s), 0 while faulted.
    power_w : float
        This period's local channel power ``sum_i v_m,i f_m,i`` (W).
    values : list of tuple
        Per port, this period's record values in :attr:`columns` order.
    """

    role = "master"
    port_columns = ("f_mc_n", "f_pc_n", "f_m_n", "v_sent_m_s", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received force command, PC force, displayed force (N),
    velocity sent to the slave site (m/s; 0 while faulted), observer (W), PC active (0/1),
    cumulative PC dissipation (J)."""
    rerun_views = (("motion", ("pos_m", "vel_m_s")), ("forces", ("cmd_n", "f_m_n", "f_mc_n", "fmeas_n")),
                   ("PO / PC", ("pobs_w", "diss_j", "pc_active")))
    """What the shipped blueprint shows per port: (view name, port columns)."""

    def __init__(self, ctrl: ControllerConfig, n_ports: int) -> None:
        self.eps = ctrl.eps
        self.ports = [tdpc.MasterPort(b_ns_per_m=ctrl.b_ns_per_m[i], eps=ctrl.eps, mode=ctrl.mode)
                      for i in range(n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_f[i]] for i in range(n_ports)]
        self.n_ports = n_ports
        self.n_remote = ctrl.n_slaves
        self.sent = [0.0] * n_ports
        self.values = [(NAN,) * len(self.port_columns)] * n_ports
        self.power_w = 0.0

    def restart(self, i: int, x_m: float) -> None:
        """Re-base port ``i`` (its device just started or recovered)."""
        self.ports[i].reset()

    def port_law(self, i: int, x_m: float, v_m_s: float, remote: list, g: float, dt_s: float) -> float:
        """Port ``i``'s law this period; returns its channel-axis actuator command (N)."""
        port = self.ports[i]
        f_mc = 0.0
        for a, f in zip(self.alpha[i], remote):
            f_mc += a * f
        f_mc *= g
        f_m = port.step(v_m_s, f_mc, dt_s)
        self.sent[i] = v_m_s
        self.power_w += v_m_s * f_m
        self.values[i] = (f_mc, port.f_pc, f_m, v_m_s, port.p_obs, 1.0 if port.active else 0.0, port.dissipated_j)
        return -f_m

    def hold(self, i: int) -> None:
        """Port ``i``'s device is faulted: nothing computed, nothing sent."""
        port = self.ports[i]
        self.sent[i] = 0.0
        self.values[i] = (NAN, NAN, NAN, 0.0, port.p_obs, 1.0 if port.active else 0.0, port.dissipated_j)


class TdpcSlaveHalf(_TdpcPorts):
    """The slave ports of the slave site, each with its PD slave controller.

    Parameters and attributes as :class:`TdpcMasterHalf`; ``sent`` is ``f_s,j`` (N)
    and ``power_w`` is ``-sum_j v_s,j f_s,j``.
    """

    role = "slave"
    port_columns = ("v_sc_m_s", "v_pc_m_s", "f_s_n", "f_sent_n", "x_cmd_m", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received velocity command, PC velocity (m/s), applied
    slave-controller force, force sent to the master site (N; 0 while faulted), commanded
    position (m), observer (W), PC active (0/1), cumulative PC dissipation (J)."""
    rerun_views = (("motion", ("pos_m", "vel_m_s", "v_sc_m_s", "v_pc_m_s")), ("forces", ("cmd_n", "f_s_n", "fmeas_n")),
                   ("PO / PC", ("pobs_w", "diss_j", "pc_active")))
    """What the shipped blueprint shows per port: (view name, port columns)."""

    def __init__(self, ctrl: ControllerConfig, n_ports: int) -> None:
        self.eps = ctrl.eps
        self.ports = [tdpc.SlavePort(b_ns_per_m=ctrl.b_ns_per_m[j], eps=ctrl.eps, mode=ctrl.mode,
                                     p_n_per_m=ctrl.p_n_per_m, d_ns_per_m=ctrl.d_ns_per_m) for j in range(n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_v[j]] for j in range(n_ports)]
        self.n_ports = n_ports
        self.n_remote = ctrl.n_masters
        self.sent = [0.0] * n_ports
        self.values = [(NAN,) * len(self.port_columns)] * n_ports
        self.power_w = 0.0

    def restart(self, j: int, x_m: float) -> None:
        """Re-base port ``j`` on the slave's position (it holds where it is)."""
        self.ports[j].reset(x_m)

    def port_law(self, j: int, x_m: float, v_m_s: float, remote: list, g: float, dt_s: float) -> float:
        port = self.ports[j]
        v_sc = 0.0
        for a, v in zip(self.alpha[j], remote):
            v_sc += a * v
        v_sc *= g
        f_s = port.step(v_sc, x_m, v_m_s, dt_s)
        self.sent[j] = f_s
        self.power_w -= port.v_cmd * f_s
        self.values[j] = (v_sc, port.v_pc, f_s, f_s, port.x_cmd, port.p_obs, 1.0 if port.active else 0.0,
                          port.dissipated_j)
        return f_s

    def hold(self, j: int) -> None:
        port = self.ports[j]
        self.sent[j] = 0.0
        self.values[j] = (NAN, NAN, NAN, 0.0, port.x_cmd, port.p_obs, 1.0 if port.active else 0.0,
                          port.dissipated_j)


def tdpc_blueprint(ports: dict[str, int]):
    """The TDPC blueprint, ``ports`` = ``{role: number of ports}``: per site a tab with a
    column of its half's ``rerun_views`` per port, then the site's views (a role with no
    ports has no tab)."""
    import rerun.blueprint as rrb

    tabs = {}
    for role, n_ports in ports.items():
        if not n_ports:
            continue
        views = (TdpcMasterHalf if role == "master" else TdpcSlaveHalf).rerun_views
        port_views = []
        for i in range(n_ports):
            base = f"/{role}/port{i}"
            port_views.append(rrb.Vertical(*(
                rrb.TimeSeriesView(origin=base, contents=[f"{base}/{c}" for c in cols], name=f"{role} {i}: {name}")
                for name, cols in views)))
        tabs[role] = rrb.Horizontal(*port_views, rrb.Vertical(*site_views(role)), name=f"{role} site")
    return two_site_blueprint(tabs)


def make_tdpc_half(ctrl: ControllerConfig, role: str, io: list[DeviceIO]):
    """The TDPC half of a site (by role) on its ports' devices."""
    half = (TdpcMasterHalf if role == "master" else TdpcSlaveHalf)(ctrl, len(io))
    half.attach(io)
    return half
