"""The control logic of one site, one loop period at a time.

A :class:`Site` owns this site's ports (the TDPC master ports (3.39), (3.42) on
the master site, the slave ports (3.40), (3.43) with their PD slave
controllers on the slave site), the safety supervisor, and the receive side of
the channel. Its :meth:`Site.step` is the real-time step; everything it needs
from other threads arrives through bounded buffers:

- ``on_frame(data, recv_ns)`` runs on the link thread: it decodes, answers
  clock pings, feeds clock pongs to the offset estimator, and appends sample
  frames to a bounded inbox (``deque(maxlen)``: the oldest are dropped, never
  blocking);
- outgoing frames go to an :class:`Outbox` drained by a sender thread;
- per-step records go into preallocated chunks handed to the monitor thread
  (:class:`Recorder`); a full pool drops the records and counts them.

Channel (3.30), (3.31), per period, with ``g`` the supervisor's remote gain::

    master i: f_mc,i = g * sum_j alpha_f[i][j] f_s,j(t - T_s)   -> f_m,i = MasterPort.step
              actuator command -f_m,i, sends v_m,i
    slave j:  v_sc,j = g * sum_i alpha_v[j][i] v_m,i(t - T_m)   -> f_s,j = SlavePort.step
              actuator command +f_s,j, sends f_s,j

Delays: each received sample's network one-way delay is
``recv_ns - (send_ns - offset_ns)`` with ``offset_ns`` = remote clock - local
clock (from the ping/pong estimator); the emulated delay ``profile(t)`` is added
at this receiver: the sample is released to the controller at
``recv_ns + emulated``. The total delay the controller sees is
``release - (send_ns - offset_ns)``: network + emulated + up to one period of
loop quantisation.

Bursts: when several samples are due in one period (after a stall), only the
newest is used; skipping samples only lowers what the channel gives out (a
falling delay, ``dT/dt < 0``), while holding the last value when nothing
arrives is ``dT/dt = 1``, which the observers cover with ``eps = 1``.

Time step: the ports and the energy integral use the actual time since the
previous step (``elapsed_ns``), the time each command was really held.

Measured contact force: where a device's samples carry ``force_n`` (a
force sensor attached: type ``sensorized``, or a double with
``force_sensor = true``), its channel-axis component (sign applied) is
recorded per port with a validity flag; it is monitoring only, never fed to
the channel. A sample flagged :attr:`~hapbridge.drivers.base.Status.SENSOR_MISSING`
(or with no or a non-finite force although the device has a sensor) is
recorded as *missing* (flag -1, value 0.0 that must not be read as a force),
counted by the supervisor and logged as an event when it starts, never as a
zero force.

Local channel power (3.26) recorded per step: master site
``sum_i v_m,i f_m,i``, slave site ``-sum_j v_s,j f_s,j`` with
``v_s = v_sc - v_pc``; the audit adds both sites' integrals into E(t).

The other axes of a multi-DOF device are held by a local spring-damper at
their first reading. No device is special-cased by name.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from hapbridge.bridge.config import SiteConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.safety import SafetySupervisor, limit_for
from hapbridge.bridge.runtime.stats import DelayRate, Ring, SeqTracker
from hapbridge.control import tdpc
from hapbridge.drivers.base import HapticDevice, Status
from hapbridge.errors import DeviceError, HapbridgeError

SITE_IDS = {"master": 0, "slave": 1}
CHUNK_STEPS = 500
"""Steps per record chunk (0.5 s at 1 kHz)."""


def record_columns(role: str, n_ports: int) -> list[str]:
    """Column names of the per-step records of a site.

    Common: ``t_ns`` (local monotonic clock), ``late_us`` (loop lateness),
    ``g`` (remote gain), ``fresh`` (samples released this step),
    ``delay_net_ms``, ``delay_emul_ms``, ``delay_total_ms`` (of the newest
    released sample; NaN when none), ``safe``, ``power_w`` (local channel power),
    ``energy_j`` (its integral), ``delay_rate`` (the latest measured
    ``|dT/dt|`` of the total delay, block means of :class:`~hapbridge.bridge.runtime.stats.DelayRate`;
    NaN before the first estimate). Per port ``i``: ``x{i}``, ``v{i}`` (channel
    axis, m, m/s), ``cmd{i}`` (actuator command on the channel axis after gains
    and clamp, N), ``in{i}`` (f_mc or v_sc), ``pc{i}`` (f_pc or v_pc), ``out{i}``
    (value sent: v_m or f_s), ``port{i}`` (f_m or f_s), ``pobs{i}`` (W),
    ``active{i}``, ``diss{i}`` (J), ``dgain{i}``, ``fmeas{i}`` (measured contact
    force on the channel axis, N, sign applied; 0.0 unless ``fsens{i}`` is 1),
    ``fsens{i}`` (force sensor: 1 valid reading, 0 no sensor or no reading, -1
    sensor attached but missing -- :data:`FSENS_MISSING`).

    Records written before ``delay_rate``, ``fmeas{i}`` and ``fsens{i}``
    existed lack them; readers look columns up by name.
    """
    cols = ["t_ns", "late_us", "g", "fresh", "delay_net_ms", "delay_emul_ms", "delay_total_ms", "safe",
            "power_w", "energy_j", "delay_rate"]
    for i in range(n_ports):
        cols += [f"x{i}", f"v{i}", f"cmd{i}", f"in{i}", f"pc{i}", f"out{i}", f"port{i}", f"pobs{i}",
                 f"active{i}", f"diss{i}", f"dgain{i}", f"fmeas{i}", f"fsens{i}"]
    return cols


_SENSOR_MISSING = int(Status.SENSOR_MISSING)
FSENS_VALID = 1.0
FSENS_NONE = 0.0
FSENS_MISSING = -1.0
"""Values of the ``fsens{i}`` record column (see :func:`record_columns`)."""


class Outbox:
    """Frames for the sender thread: a bounded deque and a wake-up event.

    An item is the frame's bytes, or a function returning them that the sender
    calls just before sending (clock pings and pongs stamp their send time so).
    ``put`` never blocks; when full the oldest frame is dropped and counted.
    """

    def __init__(self, maxlen: int = 4096) -> None:
        self.q: deque = deque(maxlen=maxlen)
        self.event = threading.Event()
        self.dropped = 0

    def put(self, data: bytes) -> None:
        if len(self.q) == self.q.maxlen:
            self.dropped += 1
        self.q.append(data)
        self.event.set()


class Recorder:
    """Preallocated record chunks moved between the loop and the monitor thread.

    The loop writes rows into the current chunk; a full chunk is queued for the
    monitor, which returns it to the free pool once consumed. With no free chunk
    the loop drops rows (counted in ``dropped_rows``) instead of allocating.
    """

    def __init__(self, columns: Sequence[str], pool: int = 16, chunk_steps: int = CHUNK_STEPS) -> None:
        self.columns = list(columns)
        self.chunk_steps = chunk_steps
        self.free: deque = deque(np.zeros((chunk_steps, len(columns))) for _ in range(pool))
        self.full: deque = deque()
        self.current: np.ndarray | None = self.free.popleft()
        self.row = 0
        self.dropped_rows = 0
        self.lock = threading.Lock()

    def write(self, values: tuple) -> None:
        cur = self.current
        if cur is None:
            if self.free:
                cur = self.current = self.free.popleft()
                self.row = 0
            else:
                self.dropped_rows += 1
                return
        cur[self.row] = values
        self.row += 1
        if self.row == self.chunk_steps:
            self.full.append((cur, self.row))
            self.current = None
            self.row = 0

    def flush_partial(self) -> None:
        """Queue the partly filled chunk (after the loop has stopped)."""
        if self.current is not None and self.row:
            self.full.append((self.current, self.row))
            self.current = None
            self.row = 0

    def take(self) -> list[np.ndarray]:
        """Monitor side: copies of the filled chunks; the chunks go back to the pool."""
        out = []
        while self.full:
            chunk, n = self.full.popleft()
            out.append(chunk[:n].copy())
            self.free.append(chunk)
        return out


class Site:
    """One site's ports, supervisor and channel receive side.

    Parameters
    ----------
    cfg : SiteConfig
    devices : sequence of HapticDevice
        Opened and activated, one per port, in port order.
    outbox : Outbox
        Where outgoing frames go.
    delay_profile : callable, optional
        ``profile(t_s) -> delay_s``: emulated delay added at this receiver.
    clock_sync : object, optional
        Offset estimator with ``add(t1, t2, t3, t4)``, ``offset_ns``,
        ``uncertainty_ns`` (offset = remote clock - local clock).
    clock : callable
        Monotonic ns clock, used only on the link thread (pong send times).
    """

    def __init__(self, cfg: SiteConfig, devices: Sequence[HapticDevice], outbox: Outbox, *,
                 delay_profile: Callable[[float], float] | None = None, clock_sync=None,
                 clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.cfg = cfg
        self.role = cfg.role
        self.is_master = cfg.role == "master"
        self.site_id = SITE_IDS[cfg.role]
        self.devices = list(devices)
        self.outbox = outbox
        self.delay_profile = delay_profile
        self.clock_sync = clock_sync
        self.clock = clock
        c = cfg.controller
        n = cfg.n_local
        self.n = n
        self.n_remote = cfg.n_remote
        self.dt_s = cfg.loop.dt_s
        self.period_ns = cfg.loop.period_ns
        if self.is_master:
            self.ports = [tdpc.MasterPort(b_ns_per_m=c.b_ns_per_m[i], eps=c.eps, mode=c.mode) for i in range(n)]
            self.alpha = [list(map(float, c.alpha_f[i])) for i in range(n)]
        else:
            self.ports = [tdpc.SlavePort(b_ns_per_m=c.b_ns_per_m[j], eps=c.eps, mode=c.mode,
                                         p_n_per_m=c.p_n_per_m, d_ns_per_m=c.d_ns_per_m) for j in range(n)]
            self.alpha = [list(map(float, c.alpha_v[j])) for j in range(n)]
        s = cfg.safety
        self.sup = SafetySupervisor(n, int(s.watchdog_ms * 1e6), int(s.ramp_ms * 1e6), s.recover_samples)
        self.max_remote_abs = s.max_remote_abs
        self.max_v = s.max_velocity_m_s
        self.max_x = s.max_position_m
        self.limits = [limit_for(d.max_force_n, dev.spec.max_force_n) for d, dev in zip(cfg.devices, self.devices)]
        self.axes = [d.axis for d in cfg.devices]
        self.has_sensor = [bool(dev.spec.has_force_sensor) for dev in self.devices]
        self.signs = [d.sign for d in cfg.devices]
        self.k_hold = [d.hold_stiffness_n_per_m for d in cfg.devices]
        self.b_hold = [d.hold_damping_ns_per_m for d in cfg.devices]
        for i, (d, dev) in enumerate(zip(cfg.devices, self.devices)):
            if dev.spec.actuated_dof <= d.axis or dev.spec.sensed_dof <= d.axis:
                raise HapbridgeError(f"devices[{i}] ({d.name}, type {d.type}): axis {d.axis} is not both sensed and "
                                     f"actuated (sensed_dof {dev.spec.sensed_dof}, actuated_dof {dev.spec.actuated_dof})")
        self.hold_x = [None] * n  # per port: start position of the held axes
        self.u = [np.zeros(dev.spec.actuated_dof) for dev in self.devices]
        self.last_cmd = [np.zeros(dev.spec.actuated_dof) for dev in self.devices]
        self.started = [False] * n

        # receive side
        self.decoder = protocol.Decoder(session=cfg.session, max_abs=1e6)
        self.inbox: deque = deque(maxlen=4096)
        self.inbox_dropped = 0
        self.pending: deque = deque(maxlen=8192)
        self.pending_dropped = 0
        self.prev_ns: int | None = None
        self.elapsed_ns = self.period_ns
        self.seq_in = SeqTracker()
        self.remote = [0.0] * self.n_remote
        self.offset_ns = 0
        self.offset_valid = False
        self.pings_answered = 0
        self.pongs = 0
        self.hello_seen = False
        self.bye_seen = False
        self.helper_priority = 0  # SCHED_FIFO priority for the link thread (set by the daemon)
        self._handler_rt = False

        # delay measurement (rings: ~10 min at 1 kHz)
        self.d_net = Ring(600_000)
        self.d_emul = Ring(600_000)
        self.d_total = Ring(600_000)
        self.rate = DelayRate()
        self.rate_exceeded = False
        self.eps = c.eps
        self.on_delay_rate = s.on_delay_rate
        self.refuse = False  # set when on_delay_rate = "refuse" trips: the daemon stops

        # send side
        self.seq_out = 0
        self.ping_seq = 0

        # records
        self.columns = record_columns(cfg.role, n)
        self.recorder = Recorder(self.columns)
        self.energy_j = 0.0
        self.t0_ns: int | None = None
        self.steps = 0
        self.last_late_us = 0.0

    # --- link thread ------------------------------------------------------------------

    def on_frame(self, data: bytes, recv_ns: int) -> None:
        """Link handler: decode and route one frame (never raises, never blocks)."""
        if self.helper_priority and not self._handler_rt:
            from hapbridge.bridge.runtime.rt_loop import setup_realtime

            self._handler_rt = True
            setup_realtime(self.helper_priority)
        frame = self.decoder.feed(data)
        if frame is None:
            return
        t = frame.type
        if t == protocol.MsgType.SAMPLES:
            if len(self.inbox) == self.inbox.maxlen:
                self.inbox_dropped += 1
            self.inbox.append((frame, recv_ns))
        elif t == protocol.MsgType.PING:
            # t3 is taken by the sender thread just before the bytes leave, so
            # the time spent in the outbox is not mistaken for path asymmetry.
            clock, site_id = self.clock, self.site_id
            self.outbox.put(lambda: protocol.encode(protocol.pong(frame, site_id, 0, recv_ns, clock())))
            self.pings_answered += 1
        elif t == protocol.MsgType.PONG:
            t1, t2, t3 = protocol.pong_times(frame)
            self.pongs += 1
            cs = self.clock_sync
            if cs is not None:
                try:
                    cs.add(t1, t2, t3, recv_ns)
                    off = cs.offset_ns
                except (ValueError, HapbridgeError):
                    return
                if off is not None and math.isfinite(off):
                    self.offset_ns = int(off)
                    self.offset_valid = True
        elif t == protocol.MsgType.HELLO:
            self.hello_seen = True
            self.sup.peer_left = False
        elif t == protocol.MsgType.BYE:
            self.bye_seen = True
            self.sup.peer_left = True

    def ping(self, now_ns: int) -> None:
        """Queue one clock ping (called from the monitor thread); its t1 is taken
        by the sender thread as it sends."""
        self.ping_seq = seq = (self.ping_seq + 1) % protocol.U32
        session, site_id, clock = self.cfg.session, self.site_id, self.clock
        self.outbox.put(lambda: protocol.encode(protocol.ping(session, site_id, 0, seq, clock())))

    def hello(self, now_ns: int, bye: bool = False) -> None:
        t = protocol.MsgType.BYE if bye else protocol.MsgType.HELLO
        self.outbox.put(protocol.encode(protocol.Frame(t, self.cfg.session, self.site_id, 0, 0, now_ns,
                                                       (float(self.n),))))

    # --- real-time step -------------------------------------------------------------------

    def _receive(self, now_ns: int) -> tuple[int, float, float, float]:
        """Move inbox frames to the delay line and release what is due."""
        inbox = self.inbox
        sup = self.sup
        nrem = self.n_remote
        lim = self.max_remote_abs
        prof = self.delay_profile
        t0 = self.t0_ns
        while inbox:
            frame, recv_ns = inbox.popleft()
            pl = frame.payload
            if len(pl) != nrem:
                sup.remote_bad(now_ns, f"sample with {len(pl)} values, expected {nrem}", nonfinite=False)
                continue
            bad = False
            for x in pl:
                if not (-lim <= x <= lim):
                    bad = True
                    break
            if bad:
                sup.remote_bad(now_ns, f"sample value beyond max_remote_abs = {lim} or non-finite: {pl}",
                               nonfinite=not all(math.isfinite(x) for x in pl))
                continue
            kind = self.seq_in.observe(frame.seq)
            if kind == 0:
                continue  # duplicate
            send_local = frame.send_ns - self.offset_ns
            net = recv_ns - send_local
            emul = 0
            if prof is not None:
                emul = int(prof((recv_ns - t0) * 1e-9) * 1e9)
            self.d_net.append(net * 1e-6)
            if kind < 0:
                continue  # late (reordered): measured, never used
            if len(self.pending) == self.pending.maxlen:
                self.pending_dropped += 1
            self.pending.append((recv_ns + emul, frame.seq, send_local, net, emul, pl))
        fresh = 0
        dn = de = dt = math.nan
        pending = self.pending
        while pending and pending[0][0] <= now_ns:
            rel, seq, send_local, net, emul, pl = pending.popleft()
            total = now_ns - send_local
            self.remote[:] = pl
            fresh += 1
            dn, de, dt = net * 1e-6, emul * 1e-6, total * 1e-6
            self.d_emul.append(de)
            self.d_total.append(dt)
            if self.rate.add(send_local, float(total)):
                if abs(self.rate.rate) > self.eps:
                    if not self.rate_exceeded:
                        self.rate_exceeded = True
                        sup.event(now_ns, "delay_rate",
                                  f"|dT/dt| = {abs(self.rate.rate):.3g} > eps = {self.eps} ({self.on_delay_rate})")
                        if self.on_delay_rate == "safe":
                            sup.forced_safe = True
                        elif self.on_delay_rate == "refuse":
                            self.refuse = True
                elif self.rate_exceeded:
                    self.rate_exceeded = False
                    if self.on_delay_rate == "safe":
                        sup.forced_safe = False
        if fresh:
            sup.remote_fresh(now_ns)
        return fresh, dn, de, dt

    def step(self, now_ns: int, late_ns: int = 0) -> None:
        """One control period at ``now_ns`` (see the module docstring)."""
        if self.t0_ns is None:
            self.t0_ns = now_ns
        # the actual time since the previous step: the ports integrate (x_cmd) and
        # the channel energy is counted over the time each command was really held
        self.elapsed_ns = now_ns - self.prev_ns if self.prev_ns is not None else self.period_ns
        self.prev_ns = now_ns
        fresh, dn, de, dtot = self._receive(now_ns)
        sup = self.sup
        g = sup.update(now_ns)
        dt = self.elapsed_ns * 1e-9
        remote = self.remote
        power = 0.0
        per_port = []
        out = [0.0] * self.n
        for i in range(self.n):
            dev = self.devices[i]
            port = self.ports[i]
            axis = self.axes[i]
            sign = self.signs[i]
            x = v = math.nan
            ok = False
            fmeas, fsens = 0.0, FSENS_NONE
            try:
                smp = dev.read()
                pos = smp.position_m
                vel = smp.velocity_m_s
                x = sign * float(pos[axis])
                v = sign * float(vel[axis])
                if self.has_sensor[i]:
                    fmeas, fsens = self._measured_force(i, smp, now_ns)
                if not (abs(x) <= self.max_x and abs(v) <= self.max_v):
                    sup.device_bad(i, now_ns, f"reading out of range (x = {x:.4g} m, v = {v:.4g} m/s)",
                                   nonfinite=not (math.isfinite(x) and math.isfinite(v)))
                else:
                    ok = True
            except DeviceError as exc:
                nonfinite = "non-finite" in str(exc)
                sup.device_bad(i, now_ns, f"{type(exc).__name__}: {exc}", nonfinite=nonfinite)
            if ok and sup.device_good(i, now_ns):
                self._restart_port(i, x)
            if ok and not self.started[i]:
                self._restart_port(i, x)
                self.started[i] = True
                self.hold_x[i] = pos.copy()
            dgain = sup.device_gain(i, now_ns)
            u = self.u[i]
            if ok and not sup.faulted[i]:
                s_in = g * tdpc.weighted_sum(self.alpha[i], remote)
                if self.is_master:
                    f_port = port.step(v, s_in, dt)
                    u_ch = -f_port
                    pc = port.f_pc
                    sent = v
                    power += v * f_port
                else:
                    f_port = port.step(s_in, x, v, dt)
                    u_ch = f_port
                    pc = port.v_pc
                    sent = f_port
                    power -= port.v_cmd * f_port
                # hold the other axes with a local spring-damper
                hx = self.hold_x[i]
                kh, bh = self.k_hold[i], self.b_hold[i]
                for a in range(u.shape[0]):
                    if a == axis:
                        u[a] = sign * u_ch
                    else:
                        u[a] = kh * (hx[a] - pos[a]) - bh * vel[a]
                if dgain < 1.0:
                    u *= dgain
                cmd = sup.clamp(u, self.limits[i])
            else:
                # faulted: ramp the last good command to zero; the bad reading is never used
                s_in = pc = f_port = math.nan
                sent = 0.0
                cmd = self.last_cmd[i] * dgain
            out[i] = sent
            try:
                if dev.is_active:
                    res = dev.command_force(cmd)
                    if res.clamped:
                        sup.force_clamps += 1
                    self.last_cmd[i][:] = res.applied_n
                    applied = float(res.applied_n[axis]) * sign
                else:
                    applied = 0.0
            except DeviceError as exc:
                sup.device_bad(i, now_ns, f"command failed: {type(exc).__name__}: {exc}", nonfinite=False)
                applied = 0.0
            per_port.append((x, v, applied, s_in, pc, sent, f_port, port.p_obs, float(port.active),
                             port.dissipated_j, dgain, fmeas, fsens))
        self.energy_j += power * dt
        # send this period's values
        self.seq_out = (self.seq_out + 1) % protocol.U32
        self.outbox.put(protocol.encode(protocol.Frame(protocol.MsgType.SAMPLES, self.cfg.session, self.site_id, 0,
                                                       self.seq_out, now_ns, tuple(out))))
        rate = abs(self.rate.rate) if self.rate.updates else math.nan
        values = [float(now_ns), late_ns * 1e-3, g, float(fresh), dn, de, dtot, float(sup.safe), power, self.energy_j,
                  rate]
        for p in per_port:
            values.extend(p)
        self.recorder.write(values)
        self.steps += 1

    def _measured_force(self, i: int, smp, now_ns: int) -> tuple[float, float]:
        """The channel-axis measured force of port ``i``'s sample and its flag.

        Returns ``(force_n, FSENS_VALID)``, or ``(0.0, FSENS_MISSING)`` -- counted
        by the supervisor -- when the sample is flagged SENSOR_MISSING or its
        force is absent, too short or non-finite.
        """
        f = smp.force_n
        axis = self.axes[i]
        missing = int(smp.status) & _SENSOR_MISSING
        # constant reasons: nothing is formatted on the loop thread
        if missing:
            detail = "sample flagged SENSOR_MISSING"
        elif f is None:
            detail = "no force in the sample"
        elif axis >= f.shape[0]:
            detail = "the force has no component on the channel axis"
        else:
            fa = float(f[axis])
            if math.isfinite(fa):
                self.sup.sensor_ok(i)
                return self.signs[i] * fa, FSENS_VALID
            detail = "non-finite force reading"
        self.sup.sensor_missing_sample(i, now_ns, detail)
        return 0.0, FSENS_MISSING

    def _restart_port(self, i: int, x: float) -> None:
        port = self.ports[i]
        if self.is_master:
            port.reset()
        else:
            port.reset(x)

    def zero_forces(self) -> None:
        """Command zero force to every active device (e-stop, shutdown)."""
        for dev in self.devices:
            try:
                if dev.is_active:
                    dev.command_force(np.zeros(dev.spec.actuated_dof))
            except DeviceError:
                pass

    # --- summaries ------------------------------------------------------------------------------

    def delay_summary(self) -> dict:
        from hapbridge.bridge.runtime.stats import percentiles

        net = percentiles(self.d_net.values())
        emul = percentiles(self.d_emul.values(), qs=(50,))
        total = percentiles(self.d_total.values())
        return {"network": net, "emulated": emul, "total": total, "rate_abs_max": self.rate.abs_max,
                "samples": self.d_total.n, "eps": self.eps}
