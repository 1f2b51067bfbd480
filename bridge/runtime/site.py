"""One site's control step, one loop period at a time.

A :class:`Site` owns this site's devices (:class:`~hapbridge.bridge.runtime.device_io.DeviceIO`),
its half of the channel (:mod:`hapbridge.bridge.runtime.ports`), the safety
supervisor, the receive side (:class:`~hapbridge.bridge.runtime.receiver.Receiver`,
fed by the link thread) and the send side (an
:class:`~hapbridge.bridge.runtime.sender.Outbox` drained by the sender thread).
Everything it shares with other threads goes through bounded buffers.

:meth:`Site.step` runs in three phases, as ros2_control's read / update /
write (the order is the same for every device, so several devices see one
consistent period):

1. **read** every device, and release the remote sample that is due;
2. **compute** the supervisor's remote gain ``g`` and every port's law;
3. **write** every device, send this period's values, record the step.

Time step: the ports and the energy integral use the actual time since the
previous step, the time each command was really held.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from hapbridge.bridge.config import SiteConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.device_io import DeviceIO
from hapbridge.bridge.runtime.ports import make_half
from hapbridge.bridge.runtime.receiver import Receiver
from hapbridge.bridge.runtime.recorder import Recorder, record_columns
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.drivers.base import HapticDevice

SITE_IDS = {"master": 0, "slave": 1}


class Site:
    """One site's devices, channel half, supervisor, receive and send sides.

    Parameters
    ----------
    cfg : SiteConfig
    devices : sequence of HapticDevice
        One per port, in port order (opened and activated before the loop).
    outbox : Outbox
        Where outgoing frames go.
    delay_profile : callable, optional
        ``profile(t_s) -> delay_s``: emulated delay added at this receiver.
    clock_sync : object, optional
        Offset estimator (see :class:`~hapbridge.bridge.runtime.receiver.Receiver`).
    clock : callable
        Monotonic ns clock, used off the loop thread (ping and pong send times).
    """

    def __init__(self, cfg: SiteConfig, devices: Sequence[HapticDevice], outbox: Outbox, *,
                 delay_profile: Callable[[float], float] | None = None, clock_sync=None,
                 clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.cfg = cfg
        self.role = cfg.role
        self.site_id = SITE_IDS[cfg.role]
        self.session = cfg.session
        self.n = n = cfg.n_local
        self.dt_s = cfg.loop.dt_s
        self.period_ns = cfg.loop.period_ns
        self.outbox = outbox
        self.clock = clock
        s = cfg.safety
        self.sup = SafetySupervisor(n, int(s.watchdog_ms * 1e6), int(s.ramp_ms * 1e6), s.recover_samples,
                                    eps=cfg.controller.eps, on_delay_rate=s.on_delay_rate)
        self.devices = list(devices)
        self.io = [DeviceIO(i, d, dev, self.sup, max_position_m=s.max_position_m, max_velocity_m_s=s.max_velocity_m_s)
                   for i, (d, dev) in enumerate(zip(cfg.devices, self.devices))]
        self.half = make_half(cfg.controller, cfg.role, n)
        self.receiver = Receiver(session=cfg.session, site_id=self.site_id, n_values=self.half.n_remote, sup=self.sup,
                                 outbox=outbox, max_remote_abs=s.max_remote_abs, delay_profile=delay_profile,
                                 clock_sync=clock_sync, clock=clock)
        self.columns = record_columns(n, self.half.columns)
        self.recorder = Recorder(self.columns)
        self._row = [0.0] * len(self.columns)
        self._samples = protocol.SampleEncoder(cfg.session, self.site_id, 0, n)
        self.prev_ns: int | None = None
        self.elapsed_ns = self.period_ns
        self.energy_j = 0.0
        self.t0_ns: int | None = None
        self.steps = 0
        self.seq_out = 0
        self.ping_seq = 0

    # --- the real-time step ------------------------------------------------------------

    def step(self, now_ns: int, late_ns: int = 0) -> None:
        """One control period at ``now_ns`` (see the module docstring)."""
        if self.t0_ns is None:
            self.t0_ns = now_ns
        self.elapsed_ns = now_ns - self.prev_ns if self.prev_ns is not None else self.period_ns
        self.prev_ns = now_ns
        dt = self.elapsed_ns * 1e-9
        io, half, sup = self.io, self.half, self.sup
        # 1. read
        for i, d in enumerate(io):
            if d.read(now_ns):
                half.restart(i, d.x_m)
        fresh, dn, de, dtot = self.receiver.release(now_ns)
        # 2. compute
        g = sup.update(now_ns)
        remote = self.receiver.values
        half.begin()
        for i, d in enumerate(io):
            if d.usable:
                d.set_command(half.compute(i, d.x_m, d.v_m_s, remote, g, dt))
            else:
                half.hold(i)
                d.set_faulted()
        # 3. write, send, record
        for d in io:
            d.write(now_ns)
        power = half.power_w
        self.energy_j += power * dt
        self.seq_out = seq = (self.seq_out + 1) % protocol.U32
        self.outbox.put(self._samples.encode(seq, now_ns, half.sent))
        row = self._row
        row[0:11] = (float(now_ns), late_ns * 1e-3, g, float(fresh), dn, de, dtot, float(sup.safe), power,
                     self.energy_j, self.receiver.rate_abs)
        k = 11
        for d, values in zip(io, half.values):
            row[k:k + 6] = (d.x_m, d.v_m_s, d.applied_n, d.dev_gain, d.fmeas_n, d.fsens)
            k += 6
            n_v = len(values)
            row[k:k + n_v] = values
            k += n_v
        self.recorder.write(row)
        self.steps += 1

    def zero_forces(self) -> None:
        """Command zero force to every active device (e-stop, shutdown)."""
        for d in self.io:
            d.zero()

    # --- send side, off the loop thread --------------------------------------------------

    def ping(self, now_ns: int) -> None:
        """Queue one clock ping (from the monitor thread); its t1 is taken by the
        sender thread as it sends."""
        self.ping_seq = seq = (self.ping_seq + 1) % protocol.U32
        session, site_id, clock = self.session, self.site_id, self.clock
        self.outbox.put(lambda: protocol.encode(protocol.ping(session, site_id, 0, seq, clock())))

    def hello(self, now_ns: int, bye: bool = False) -> None:
        """Queue a HELLO (or the BYE of a deliberate stop)."""
        t = protocol.MsgType.BYE if bye else protocol.MsgType.HELLO
        self.outbox.put(protocol.encode(protocol.Frame(t, self.session, self.site_id, 0, 0, now_ns,
                                                       (float(self.n),))))

    def delay_summary(self) -> dict:
        return self.receiver.delay_summary(self.cfg.controller.eps)
