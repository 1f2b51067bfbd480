"""A site's half of the TDPC channel: the ports it owns and what it sends.

The switching TDPC of ``docs/tdpc.md`` split across two sites: the master
site holds the master ports (3.39), (3.42), the slave site the slave ports
(3.40), (3.43) with their PD slave controllers. Per period, with ``g`` the
safety supervisor's remote gain::

    master i: f_mc,i = g * sum_j alpha_f[i][j] f_s,j(t - T_s)  -> f_m,i = MasterPort.step
              channel-axis command -f_m,i, sends v_m,i
    slave j:  v_sc,j = g * sum_i alpha_v[j][i] v_m,i(t - T_m)  -> f_s,j = SlavePort.step
              channel-axis command +f_s,j, sends f_s,j

(the weighted sums are :func:`hapbridge.control.tdpc.weighted_sum`). Local
channel power (3.26): master site ``sum_i v_m,i f_m,i``, slave site
``-sum_j v_s,j f_s,j`` with ``v_s = v_sc - v_pc``; the audit (and the offline
runner) adds both sites' integrals into E(t).

Both halves are :class:`~hapbridge.bridge.runtime.channel.ChannelHalf`\\ s on one
device per port (:class:`~hapbridge.bridge.runtime.device_io.DeviceIO`): a
port whose device (re)starts is re-based (:meth:`restart`), a port whose
reading may not be used is held (:meth:`hold`: its command ramps out and it
sends 0), and a law output that is not finite (the conventional baseline's
division, docs/tdpc.md section 6) is never commanded: the port is faulted
(:meth:`~hapbridge.bridge.runtime.safety.SafetySupervisor.law_bad`) and
recovers like a device fault, re-based.
"""

from __future__ import annotations

import math

from hapbridge.bridge.config import ControllerConfig
from hapbridge.bridge.runtime.device_io import DEVICE_COLUMNS, DeviceIO, device_ports
from hapbridge.bridge.runtime.recorder import port_column
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.control import tdpc

NAN = math.nan
_N_DEV = len(DEVICE_COLUMNS)


class _TdpcHalf:
    """What the two TDPC halves share: one device per port, read / compute / write / record
    (see the module docstring); a subclass gives each port's law and hold."""

    role = ""
    port_columns: tuple[str, ...] = ()
    send_ok = True
    parameter = 0.0

    def __init__(self, ctrl: ControllerConfig, io: list[DeviceIO], sup: SafetySupervisor | None) -> None:
        self.io = io
        self.sup = sup
        self.n_ports = n = len(io)
        self.eps = ctrl.eps
        self.columns = [port_column(c, i) for i in range(n) for c in (*DEVICE_COLUMNS, *self.port_columns)]
        self.sent = [0.0] * n
        self.session_ports = self.sample_values = (ctrl.n_masters, ctrl.n_slaves)   # one value per port each way
        self.values = [(NAN,) * len(self.port_columns)] * n
        """Per port, this period's record values in :attr:`port_columns` order."""
        self.power_w = 0.0
        self.meta: dict = {}

    @classmethod
    def build(cls, cfg, devices, sup):
        """The half of site config ``cfg`` on its ``devices`` (one per port)."""
        return cls(cfg.controller, device_ports(cfg, devices, sup), sup)

    def read(self, now_ns: int) -> None:
        for i, d in enumerate(self.io):
            if d.read(now_ns):
                self.restart(i, now_ns)

    def compute(self, now_ns: int, remote, g: float, dt_s: float) -> None:
        self.power_w = 0.0
        law = self.port_law
        for i, d in enumerate(self.io):
            if not d.usable:
                self.hold(i, now_ns)
                continue
            u = law(i, d.x_m, d.v_m_s, remote, g, dt_s)
            if math.isfinite(u):
                d.set_command(u)
            else:
                self.sup.law_bad(i, now_ns, "the port law gave a non-finite force")
                self.hold(i, now_ns)

    def write(self, now_ns: int) -> None:
        for d in self.io:
            d.write(now_ns)

    def record(self, row: list, k: int) -> None:
        for d, values in zip(self.io, self.values):
            d.record(row, k)
            k += _N_DEV
            n_v = len(values)
            row[k:k + n_v] = values
            k += n_v

    def zero(self) -> None:
        for d in self.io:
            d.zero()


class TdpcMasterHalf(_TdpcHalf):
    """The master ports of the master site.

    Parameters
    ----------
    ctrl : ControllerConfig
    io : list of DeviceIO
        One per master port, in port order.
    sup : SafetySupervisor
        Told about a port law's non-finite output.

    Attributes
    ----------
    sent : list of float, shape (n_ports,)
        What goes to the slave site this period: ``v_m,i`` (m/s), 0 while held.
    power_w : float
        This period's local channel power ``sum_i v_m,i f_m,i`` (W).
    """

    role = "master"
    port_columns = ("f_mc_n", "f_pc_n", "f_m_n", "v_sent_m_s", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received force command, PC force, displayed force (N),
    velocity sent to the slave site (m/s; 0 while held), observer (W), PC active (0/1),
    cumulative PC dissipation (J)."""

    def __init__(self, ctrl: ControllerConfig, io: list[DeviceIO], sup: SafetySupervisor | None) -> None:
        super().__init__(ctrl, io, sup)
        self.ports = [tdpc.MasterPort(b_ns_per_m=ctrl.b_ns_per_m[i], eps=ctrl.eps, mode=ctrl.mode)
                      for i in range(self.n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_f[i]] for i in range(self.n_ports)]
        self.n_remote = ctrl.n_slaves

    def restart(self, port: int, now_ns: int) -> None:
        """Re-base master port ``port`` (its device just started or recovered)."""
        self.ports[port].reset()

    def port_law(self, i: int, x_m: float, v_m_s: float, remote, g: float, dt_s: float) -> float:
        """Port ``i``'s law this period; returns its channel-axis actuator command (N)."""
        port = self.ports[i]
        f_mc = tdpc.weighted_sum(self.alpha[i], remote) * g         # (3.31)
        f_m = port.step(v_m_s, f_mc, dt_s)
        self.sent[i] = v_m_s
        self.power_w += v_m_s * f_m
        self.values[i] = (f_mc, port.f_pc, f_m, v_m_s, port.p_obs, 1.0 if port.active else 0.0, port.dissipated_j)
        return -f_m

    def hold(self, port: int, now_ns: int) -> None:
        """Master port ``port``'s reading may not be used: nothing computed, 0 sent, its command ramps out."""
        p = self.ports[port]
        self.sent[port] = 0.0
        self.values[port] = (NAN, NAN, NAN, 0.0, p.p_obs, 1.0 if p.active else 0.0, p.dissipated_j)
        self.io[port].set_faulted()


class TdpcSlaveHalf(_TdpcHalf):
    """The slave ports of the slave site, each with its PD slave controller.

    Parameters and attributes as :class:`TdpcMasterHalf`; ``sent`` is ``f_s,j`` (N)
    and ``power_w`` is ``-sum_j v_s,j f_s,j``.
    """

    role = "slave"
    port_columns = ("v_sc_m_s", "v_pc_m_s", "f_s_n", "f_sent_n", "x_cmd_m", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received velocity command, PC velocity (m/s), applied
    slave-controller force, force sent to the master site (N; 0 while held), commanded
    position (m), observer (W), PC active (0/1), cumulative PC dissipation (J)."""

    def __init__(self, ctrl: ControllerConfig, io: list[DeviceIO], sup: SafetySupervisor | None) -> None:
        super().__init__(ctrl, io, sup)
        self.ports = [tdpc.SlavePort(b_ns_per_m=ctrl.b_ns_per_m[j], eps=ctrl.eps, mode=ctrl.mode,
                                     p_n_per_m=ctrl.p_n_per_m[j], d_ns_per_m=ctrl.d_ns_per_m[j])
                      for j in range(self.n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_v[j]] for j in range(self.n_ports)]
        self.n_remote = ctrl.n_masters

    def restart(self, port: int, now_ns: int) -> None:
        """Re-base slave port ``port`` on the slave's position (it holds where it is)."""
        self.ports[port].reset(self.io[port].x_m)

    def port_law(self, j: int, x_m: float, v_m_s: float, remote, g: float, dt_s: float) -> float:
        """Port ``j``'s law this period; returns its channel-axis actuator command (N)."""
        port = self.ports[j]
        v_sc = tdpc.weighted_sum(self.alpha[j], remote) * g         # (3.30)
        f_s = port.step(v_sc, x_m, v_m_s, dt_s)
        self.sent[j] = f_s
        self.power_w -= port.v_cmd * f_s
        self.values[j] = (v_sc, port.v_pc, f_s, f_s, port.x_cmd, port.p_obs, 1.0 if port.active else 0.0,
                          port.dissipated_j)
        return f_s

    def hold(self, port: int, now_ns: int) -> None:
        """Slave port ``port``'s reading may not be used: nothing computed, 0 sent, its command ramps out."""
        p = self.ports[port]
        self.sent[port] = 0.0
        self.values[port] = (NAN, NAN, NAN, 0.0, p.x_cmd, p.p_obs, 1.0 if p.active else 0.0, p.dissipated_j)
        self.io[port].set_faulted()
