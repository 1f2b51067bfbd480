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

A half has ``n_ports`` local ports and expects ``n_remote`` values per remote
sample; :meth:`compute` is one port's law for one period and returns the
channel-axis command, :meth:`hold` a port whose device is faulted (its
reading is never used). Its record columns carry units and never change
unit with the site's role (:attr:`columns`).
"""

from __future__ import annotations

import math

from hapbridge.bridge.config import ControllerConfig
from hapbridge.control import tdpc

NAN = math.nan


class TdpcMasterHalf:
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
    columns = ("f_mc_n", "f_pc_n", "f_m_n", "v_sent_m_s", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received force command, PC force, displayed force (N),
    velocity sent to the slave site (m/s; 0 while faulted), observer (W), PC active (0/1),
    cumulative PC dissipation (J)."""

    def __init__(self, ctrl: ControllerConfig, n_ports: int) -> None:
        self.ports = [tdpc.MasterPort(b_ns_per_m=ctrl.b_ns_per_m[i], eps=ctrl.eps, mode=ctrl.mode)
                      for i in range(n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_f[i]] for i in range(n_ports)]
        self.n_ports = n_ports
        self.n_remote = ctrl.n_slaves
        self.sent = [0.0] * n_ports
        self.values = [(NAN,) * len(self.columns)] * n_ports
        self.power_w = 0.0

    def begin(self) -> None:
        """Start a period (before the ports' :meth:`compute` / :meth:`hold`)."""
        self.power_w = 0.0

    def restart(self, i: int, x_m: float) -> None:
        """Re-base port ``i`` (its device just started or recovered)."""
        self.ports[i].reset()

    def compute(self, i: int, x_m: float, v_m_s: float, remote: list, g: float, dt_s: float) -> float:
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


class TdpcSlaveHalf:
    """The slave ports of the slave site, each with its PD slave controller.

    Parameters and attributes as :class:`TdpcMasterHalf`; ``sent`` is ``f_s,j`` (N)
    and ``power_w`` is ``-sum_j v_s,j f_s,j``.
    """

    role = "slave"
    columns = ("v_sc_m_s", "v_pc_m_s", "f_s_n", "f_sent_n", "x_cmd_m", "pobs_w", "pc_active", "diss_j")
    """Per-port record columns: received velocity command, PC velocity (m/s), applied
    slave-controller force, force sent to the master site (N; 0 while faulted), commanded
    position (m), observer (W), PC active (0/1), cumulative PC dissipation (J)."""

    def __init__(self, ctrl: ControllerConfig, n_ports: int) -> None:
        self.ports = [tdpc.SlavePort(b_ns_per_m=ctrl.b_ns_per_m[j], eps=ctrl.eps, mode=ctrl.mode,
                                     p_n_per_m=ctrl.p_n_per_m, d_ns_per_m=ctrl.d_ns_per_m) for j in range(n_ports)]
        self.alpha = [[float(a) for a in ctrl.alpha_v[j]] for j in range(n_ports)]
        self.n_ports = n_ports
        self.n_remote = ctrl.n_masters
        self.sent = [0.0] * n_ports
        self.values = [(NAN,) * len(self.columns)] * n_ports
        self.power_w = 0.0

    def begin(self) -> None:
        self.power_w = 0.0

    def restart(self, j: int, x_m: float) -> None:
        """Re-base port ``j`` on the slave's position (it holds where it is)."""
        self.ports[j].reset(x_m)

    def compute(self, j: int, x_m: float, v_m_s: float, remote: list, g: float, dt_s: float) -> float:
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


def make_half(ctrl: ControllerConfig, role: str, n_ports: int):
    """The channel half of a site (by role)."""
    return (TdpcMasterHalf if role == "master" else TdpcSlaveHalf)(ctrl, n_ports)
