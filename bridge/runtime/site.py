"""One site's control step, one loop period at a time.

A :class:`Site` owns this site's devices and its half of the channel (a
:class:`~hapbridge.bridge.runtime.channel.ChannelHalf` made by
:func:`~hapbridge.bridge.runtime.channel.make_half` for the config's channel
and role: the TDPC ports of :mod:`~hapbridge.bridge.runtime.ports`, the ARC
halves of :mod:`~hapbridge.bridge.runtime.arc`; the site never asks which),
the safety supervisor, the receive side
(:class:`~hapbridge.bridge.runtime.receiver.Receiver`, fed by the link thread)
and the send side (an :class:`~hapbridge.bridge.runtime.sender.Outbox`
drained by the sender thread). Everything it shares with other threads goes
through bounded buffers. The daemon steps it on the wall clock, ``hapbridge
sim`` and the tests on a fake one (:mod:`~hapbridge.bridge.runtime.lockstep`).

:meth:`Site.step` runs in three phases, as ros2_control's read / update /
write (the order is the same for every device, so several devices see one
consistent period):

1. **read** every device (or the plant), and release the remote sample that is due;
2. **compute** the supervisor's remote gain ``g`` and the channel half's laws;
3. **write** every device (the plant steps its physics), send this period's
   values, record the step.

Time step: the energy integral counts the actual time since the previous step
(the time each command was really held), but no control law integrates over
more than ``loop.max_step_periods`` periods in one step (counted in
``dt_bounded_steps``). A gap longer than ``loop.stall_periods`` periods is a
stall of this site's own loop: a fault for the supervisor (safe state, ramps,
recovery once fresh samples flow again).

Identity: the site draws a random ``boot`` (its incarnation) when it is built;
every frame carries it, and the incarnation it has adopted as its peer
(``peer_boot``). It says HELLO at start, every second (from the monitor
thread) and at once to a new peer; the HELLO (:meth:`Site.hello_body`) names its
role, the session's ports as it is configured, its channel parameter and the
digest of what both sites must agree on (:meth:`Site.agreement`). It sends
samples only while it is paired -- its peer has adopted this incarnation too
(:attr:`Receiver.paired`) -- and addresses each to that peer.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable, Sequence

from hapbridge.bridge.config import SiteConfig
from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.channel import ChannelHalf, make_half
from hapbridge.bridge.runtime.receiver import Receiver
from hapbridge.bridge.runtime.recorder import SITE_COLUMNS, Recorder
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.drivers.base import HapticDevice

SITE_IDS = {"master": 0, "slave": 1}
NAN = math.nan
_N_SITE = len(SITE_COLUMNS)


def new_boot() -> int:
    """A random incarnation id: a nonzero u32."""
    return secrets.randbelow((1 << 32) - 1) + 1


class Site:
    """One site's devices, channel half, supervisor, receive and send sides.

    Parameters
    ----------
    cfg : SiteConfig
    devices : sequence of HapticDevice
        One per port, in port order (opened and activated before the loop);
        none on an ARC slave site, which builds its plant from ``cfg.plant``.
    outbox : Outbox
        Where outgoing frames go.
    delay_profile : callable, optional
        ``profile(t_s) -> delay_s``: emulated delay added at this receiver.
    clock_sync : object, optional
        Offset estimator (see :class:`~hapbridge.bridge.runtime.receiver.Receiver`).
    key : bytes, optional
        Pre-shared key authenticating every frame (``[link] psk_file``).
    boot : int, optional
        This site's incarnation (random by default).
    clock : callable
        Monotonic ns clock, used off the loop thread (ping and pong send times).
    """

    def __init__(self, cfg: SiteConfig, devices: Sequence[HapticDevice], outbox: Outbox, *,
                 delay_profile: Callable[[float], float] | None = None, clock_sync=None, key: bytes | None = None,
                 boot: int | None = None, clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.cfg = cfg
        self.role = cfg.role
        self.site_id = SITE_IDS[cfg.role]
        self.session = cfg.session
        self.boot = boot if boot is not None else new_boot()
        self.key = key
        self.channel = protocol.CHANNELS[cfg.channel]
        self.n = n = cfg.n_local
        self.dt_s = cfg.loop.dt_s
        self.period_ns = cfg.loop.period_ns
        self.max_step_ns = cfg.loop.max_step_periods * self.period_ns
        self.stall_ns = cfg.loop.stall_periods * self.period_ns
        self.outbox = outbox
        self.clock = clock
        s = cfg.safety
        self.sup = SafetySupervisor(n, s, eps=cfg.controller.eps, period_ns=self.period_ns)
        self.devices = list(devices)
        self.half: ChannelHalf = make_half(cfg, self.devices, self.sup)
        self.plant = getattr(self.half, "plant", None)
        """The simulated plant where the half drives one (the start-up checks time its step)."""
        self.io = self.half.io
        """The local device ports (their limits go into the report)."""
        self.hello_body = self._hello_body()
        self.receiver = Receiver(session=cfg.session, site_id=self.site_id, boot=self.boot, channel=self.channel,
                                 n_values=self.half.n_remote, sup=self.sup, outbox=outbox,
                                 max_remote_abs=s.max_remote_abs, stale_ns=self.sup.watchdog_ns,
                                 delay_profile=delay_profile, clock_sync=clock_sync, key=key, clock=clock,
                                 hello=self.hello_body, role=cfg.role,
                                 source=str(cfg.source) if cfg.source is not None else "the site config",
                                 shared_medium=cfg.link.get("kind", "zenoh") == "zenoh")
        self.receiver.on_new_peer = self.hello
        self.columns = [*SITE_COLUMNS, *self.half.columns]
        self.recorder = Recorder(self.columns)
        self.row = [0.0] * len(self.columns)
        """The last step's record row (reused every step)."""
        self._samples = protocol.SampleEncoder(cfg.session, self.site_id, 0, len(self.half.sent), boot=self.boot,
                                               channel=self.channel, key=key)
        self.prev_ns: int | None = None
        self.energy_j = 0.0
        self.t0_ns: int | None = None
        self.steps = 0
        self.dt_bounded_steps = 0
        self.samples_held_back = 0  # periods with no identified peer: nothing sent
        self.seq_out = 0
        self.ping_seq = 0
        self.shutdown_requested = False
        self.leaving = False  # the BYE is queued: no HELLO after it

    # --- the real-time step ------------------------------------------------------------

    def step(self, now_ns: int, late_ns: int = 0) -> None:
        """One control period at ``now_ns`` (see the module docstring)."""
        sup = self.sup
        if self.t0_ns is None:
            self.t0_ns = now_ns
        elapsed = now_ns - self.prev_ns if self.prev_ns is not None else self.period_ns
        self.prev_ns = now_ns
        if elapsed > self.stall_ns:
            sup.loop_stall(now_ns, elapsed)
        step_ns = elapsed
        if step_ns > self.max_step_ns:
            step_ns = self.max_step_ns
            self.dt_bounded_steps += 1
        dt = step_ns * 1e-9
        if self.shutdown_requested and not sup.shutting_down:
            sup.begin_shutdown(now_ns)
        half = self.half
        # 1. read
        half.read(now_ns)
        rx = self.receiver
        fresh, dn, de, dtot = rx.release(now_ns)
        # 2. compute
        g = sup.update(now_ns)
        remote = rx.values
        half.compute(now_ns, remote, g, dt)
        # 3. write, send, record
        half.write(now_ns)
        power = half.power_w
        self.energy_j += power * elapsed * 1e-9
        if rx.paired and half.send_ok:
            self.seq_out = seq = (self.seq_out + 1) % protocol.U32
            self.outbox.put(self._samples.encode(seq, now_ns, half.sent, rx.peer_boot))
        else:
            self.samples_held_back += 1
        cs = rx.clock_sync
        unc = cs.uncertainty_ns if (cs is not None and rx.offset_valid) else None
        row = self.row
        row[0:_N_SITE] = (float(now_ns), late_ns * 1e-3, dt * 1e3, g, float(fresh), dn, de, dtot,
                          rx.held_age_ms(now_ns), float(sup.safe), power, self.energy_j, rx.rate_abs,
                          rx.offset_ns * 1e-3 if rx.offset_valid else NAN, unc * 1e-3 if unc is not None else NAN)
        half.record(row, _N_SITE)
        self.recorder.write(row)
        self.steps += 1

    def zero_forces(self) -> None:
        """Command zero force to every active device (the last resort of a stop; the
        normal stop ramps the forces out first, see :attr:`shutdown_requested`)."""
        self.half.zero()

    # --- send side, off the loop thread --------------------------------------------------

    def ping(self, now_ns: int) -> None:
        """Queue one clock ping (from the monitor thread); its t1 is taken by the
        sender thread as it sends."""
        self.ping_seq = seq = (self.ping_seq + 1) % protocol.U32
        session, site_id, clock, boot, key, channel = (self.session, self.site_id, self.clock, self.boot, self.key,
                                                       self.channel)
        adopted = self.receiver.adopted
        self.outbox.put(lambda: protocol.encode(protocol.ping(session, site_id, 0, seq, clock(), boot=boot,
                                                              channel=channel, peer_boot=adopted), key=key))

    def hello(self, now_ns: int, bye: bool = False) -> None:
        """Queue a HELLO (or the BYE of a deliberate stop; no HELLO follows a BYE, so a
        periodic one from the monitor thread cannot undo the goodbye)."""
        if bye:
            self.leaving = True
        elif self.leaving:
            return
        self.outbox.put(self.hello_bytes(now_ns, bye))

    def hello_bytes(self, now_ns: int, bye: bool = False, peer_boot: int | None = None) -> bytes:
        """This site's HELLO (or BYE), naming ``peer_boot`` as its adopted peer (default: the
        incarnation the receiver has adopted, 0 for none)."""
        t = protocol.MsgType.BYE if bye else protocol.MsgType.HELLO
        pb = self.receiver.adopted if peer_boot is None else peer_boot
        return protocol.encode(protocol.Frame(t, self.session, self.site_id, 0, 0, now_ns, self.hello_body,
                                              self.boot, self.channel, pb), key=self.key)

    def ports(self) -> tuple[int, int]:
        """(master ports, slave ports) of the session as this site is configured."""
        return self.half.session_ports

    def agreement(self) -> dict:
        """What both sites of the session must agree on; its digest travels in every HELLO.

        Two sites whose agreements differ refuse each other. The fields the HELLO also
        carries one by one (ports, values per direction, parameter) are named when they
        differ; the digest covers the rest (the N-site session of a later issue adds its
        weights and port map here).
        """
        n_m, n_s = self.ports()
        m2s, s2m = self.half.sample_values
        return protocol.two_site_agreement(self.cfg.channel, self.half.parameter, n_m, n_s, m2s, s2m)

    def _hello_body(self) -> protocol.Hello:
        n_m, n_s = self.ports()
        return protocol.Hello(protocol.ROLE_BITS[self.role], n_m, n_s, len(self.half.sent), self.half.n_remote,
                              float(self.half.parameter), protocol.agreement_digest(self.agreement()))

    def meta(self) -> dict:
        """The run metadata stored with the records (read back by the audit)."""
        return {"role": self.role, "session": self.session, "dt_s": self.dt_s, "n_ports": self.n,
                "boot": self.boot, "channel": self.channel, "channel_kind": self.cfg.channel,
                "devices": [d.name for d in self.cfg.devices], **self.half.meta}

    def delay_summary(self, recent: int | None = None) -> dict:
        return self.receiver.delay_summary(self.cfg.controller.eps, recent)
