"""The receive side of a site: frames from the link thread to the loop, with
their measured and emulated delays, the peer's identity and the age rule.

The link thread calls :meth:`Receiver.on_frame` for every frame: it decodes,
answers clock pings and feeds clock pongs to the offset estimator at once (their
timestamps matter), and appends every other frame -- samples, HELLO, BYE, in
the order they came -- to a bounded inbox (``deque(maxlen)``: the oldest are
dropped and counted, never blocking). The loop thread calls
:meth:`Receiver.release` once per period and handles them in order.

The peer: a HELLO names the peer's incarnation (its ``boot``), its values per
sample and its channel parameter (:func:`~hapbridge.bridge.net.protocol.hello_payload`);
a HELLO whose values per sample or parameter differ from this site's
expectation is refused and counted (``peer_mismatch``: the two configs
disagree on the ports or on ``k_m``), so such a peer never gets or gives a
sample. Samples of any
other incarnation are dropped. A HELLO with a new boot is a restarted peer: it
is adopted -- the sequence tracking, the pending samples and the delay-rate
state start again -- when the current peer has gone quiet (no sample for the
watchdog time) or said goodbye; while the current peer is still sending, a
second incarnation is refused and counted (a forged or misconfigured sender
must not take the channel over). Until a peer has said HELLO the site sends no
samples (:attr:`peer_ready`).

Delays: each received sample's network one-way delay is
``recv_ns - (send_ns - offset_ns)`` with ``offset_ns`` = remote clock - local
clock (from the ping/pong estimator); the emulated delay ``profile(t)`` is
added at this receiver: the sample is released to the controller at
``recv_ns + emulated``. The total delay the controller sees is
``release - (send_ns - offset_ns)``: network + emulated + up to one period of
loop quantisation. Its rate ``dT/dt`` is measured from block means
(:class:`~hapbridge.bridge.runtime.stats.DelayRate`); what to do when it
exceeds the observers' bound is the safety supervisor's decision.

The age rule: a sample's *age* is its total delay minus the emulated part
(what the network and the two loops added). A sample older than the watchdog
is never released as fresh, however it arrives (a burst after a stall of
either site, a frame held in a socket buffer): it is measured and counted as
``stale``, and it neither drives the channel nor resets the watchdog.

Bursts: when several fresh samples are due in one period, only the newest is
used; skipping samples only lowers what the channel gives out (a falling
delay, ``dT/dt < 0``), while holding the last value when nothing arrives is
``dT/dt = 1``, which the observers cover with ``eps = 1``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.stats import DelayRate, Ring, SeqTracker, percentiles
from hapbridge.errors import HapbridgeError

DELAY_RING = 600_000
"""Delay samples kept for the summaries (~10 min at 1 kHz)."""

DROP_REASONS = ("unknown_boot", "stale", "seq_jump", "inbox_full", "pending_full")
"""Why a received sample was not used (besides duplicates, reordering, too old and
the supervisor's invalid values), each counted in :attr:`Receiver.dropped`."""

_SAMPLES, _HELLO, _BYE, _PING, _PONG = (protocol.MsgType.SAMPLES, protocol.MsgType.HELLO, protocol.MsgType.BYE,
                                        protocol.MsgType.PING, protocol.MsgType.PONG)


class Receiver:
    """One site's receive side (see the module docstring).

    Parameters
    ----------
    session : int
        Session id every accepted frame must carry.
    site_id : int
        This site's id (0 master, 1 slave) in the frames it answers with.
    boot : int
        This site's incarnation (in its pongs).
    channel : int
        The channel kind every accepted frame must carry.
    n_values : int
        Values per SAMPLES frame (the remote ports' count).
    sup : SafetySupervisor
        Told about refused samples, fresh samples and delay-rate estimates.
    outbox : Outbox
        Where clock pongs go.
    max_remote_abs : float
        Remote values beyond this magnitude (or non-finite) are refused.
    stale_ns : int
        The age beyond which a sample is never used (the watchdog).
    delay_profile : callable, optional
        ``profile(t_s) -> delay_s``: emulated delay added at this receiver.
    clock_sync : object, optional
        Offset estimator with ``add(t1, t2, t3, t4)``, ``offset_ns`` and ``reset()``
        (offset = remote clock - local clock).
    key : bytes, optional
        Pre-shared key: every frame must carry a valid authentication tag.
    clock : callable
        Monotonic ns clock, used on the link thread (pong send times).
    parameter : float
        The channel parameter a peer's HELLO must carry (``k_m`` for ARC, 0 for TDPC).
    """

    def __init__(self, *, session: int, site_id: int, boot: int, channel: int, n_values: int,
                 sup: SafetySupervisor, outbox: Outbox, max_remote_abs: float, stale_ns: int,
                 delay_profile: Callable[[float], float] | None = None, clock_sync=None, key: bytes | None = None,
                 clock: Callable[[], int] = time.perf_counter_ns, parameter: float = 0.0) -> None:
        self.session = session
        self.site_id = site_id
        self.boot = boot
        self.channel = channel
        self.n_values = n_values
        self.parameter = float(parameter)
        self.peer_mismatch = 0
        self.sup = sup
        self.outbox = outbox
        self.max_remote_abs = float(max_remote_abs)
        self.stale_ns = int(stale_ns)
        self.delay_profile = delay_profile
        self.clock_sync = clock_sync
        self.key = key
        self.clock = clock
        self.decoder = protocol.Decoder(session=session, max_abs=1e6, channel=channel, key=key)
        self.inbox: deque = deque(maxlen=4096)
        self.pending: deque = deque(maxlen=8192)
        self.seq = SeqTracker()
        self.values = [0.0] * n_values
        """The newest released remote sample (held between releases)."""
        self._held_origin_ns: int | None = None  # send time (local clock) + emulated delay of the held sample
        self.dropped = {r: 0 for r in DROP_REASONS}
        self.samples_received = 0
        self.peer_boot: int | None = None
        self.peer_restarts = 0
        self.boot_rejected = 0
        self._last_accepted_ns: int | None = None
        self.offset_ns = 0
        self.offset_valid = False
        self.pings_answered = 0
        self.pongs = 0
        self.hello_seen = False
        self.bye_seen = False
        self.t0_ns: int | None = None
        self.d_net = Ring(DELAY_RING)
        self.d_emul = Ring(DELAY_RING)
        self.d_total = Ring(DELAY_RING)
        self.rate = DelayRate()
        self.on_link_thread: Callable[[], None] | None = None
        """Called once from the first frame's link thread (the daemon raises its priority there)."""
        self.on_new_peer: Callable[[int], None] | None = None
        """Called on the loop thread with ``now_ns`` when a peer (or a restarted one) is adopted."""

    @property
    def peer_ready(self) -> bool:
        """A peer has identified itself (HELLO) and has not said goodbye."""
        return self.peer_boot is not None and not self.bye_seen

    def check_hello(self, data: bytes) -> bool:
        """For a link's handshake: ``data`` is a valid HELLO of this session, channel and key."""
        frame = self.decoder.check(data)
        return frame is not None and frame.type == _HELLO and self.mismatch(frame) is None

    def mismatch(self, frame) -> str | None:
        """Why a HELLO's peer cannot be this site's peer (None: it can)."""
        pl = frame.payload
        if len(pl) != 3:
            return f"a HELLO with {len(pl)} values (a different build or protocol)"
        if pl[1] != self.n_values:
            return f"the peer sends {pl[1]:g} values per sample, this site expects {self.n_values} (port counts differ)"
        if pl[2] != self.parameter:
            return f"the peer's channel parameter is {pl[2]:g}, this site's {self.parameter:g} (k_m differs)"
        return None

    # --- link thread ------------------------------------------------------------------

    def on_frame(self, data: bytes, recv_ns: int) -> None:
        """Link handler: decode and route one frame (never raises, never blocks)."""
        if self.on_link_thread is not None:
            first, self.on_link_thread = self.on_link_thread, None
            first()
        frame = self.decoder.feed(data)
        if frame is None:
            return
        t = frame.type
        if t == _PING:
            # t3 is taken by the sender thread just before the bytes leave, so
            # the time spent in the outbox is not mistaken for path asymmetry.
            clock, site_id, boot, key = self.clock, self.site_id, self.boot, self.key
            self.outbox.put(lambda: protocol.encode(protocol.pong(frame, site_id, 0, recv_ns, clock(), boot=boot),
                                                    key=key))
            self.pings_answered += 1
        elif t == _PONG:
            if frame.boot != self.peer_boot:
                return  # a pong of another incarnation says nothing about this peer's clock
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
        else:
            if t == _SAMPLES:
                self.samples_received += 1
            if len(self.inbox) == self.inbox.maxlen:
                self.dropped["inbox_full"] += 1
            self.inbox.append((frame, recv_ns))

    # --- loop thread ------------------------------------------------------------------

    def _hello(self, frame, now_ns: int) -> None:
        why = self.mismatch(frame)
        if why is not None:
            self.peer_mismatch += 1
            if self.peer_mismatch == 1:
                self.sup.event(now_ns, "peer_mismatch", f"HELLO refused (boot {frame.boot:08x}): {why}")
            return
        self.hello_seen = True
        boot = frame.boot
        if boot == self.peer_boot:
            if self.bye_seen:  # the same incarnation after a goodbye: it is back
                self.bye_seen = False
                self.sup.peer_left = False
            return
        quiet = self._last_accepted_ns is None or now_ns - self._last_accepted_ns > self.stale_ns
        if self.peer_boot is not None and not (quiet or self.bye_seen):
            self.boot_rejected += 1
            if self.boot_rejected == 1:
                self.sup.event(now_ns, "peer_refused", f"HELLO of a second incarnation (boot {boot:08x}) while the "
                                                       f"peer (boot {self.peer_boot:08x}) is still sending")
            return
        if self.peer_boot is not None:
            self.peer_restarts += 1
            self.sup.event(now_ns, "peer_restart", f"new incarnation of the peer (boot {boot:08x}, was "
                                                   f"{self.peer_boot:08x}): tracking starts again")
        self.peer_boot = boot
        self.bye_seen = False
        self.sup.peer_left = False
        self.seq.reset()
        self.pending.clear()
        self.rate.reset()
        if self.clock_sync is not None:
            self.clock_sync.reset()  # the offset in use stays until a new exchange replaces it
        if self.on_new_peer is not None:
            self.on_new_peer(now_ns)

    def release(self, now_ns: int) -> tuple[int, float, float, float]:
        """Handle the inbox and release the newest fresh sample that is due at ``now_ns``.

        Returns
        -------
        fresh : int
            Fresh samples released this period (:attr:`values` holds the newest).
        net_ms, emul_ms, total_ms : float
            Delays of the newest released sample (NaN when none).
        """
        if self.t0_ns is None:
            self.t0_ns = now_ns
        inbox = self.inbox
        sup = self.sup
        nrem = self.n_values
        lim = self.max_remote_abs
        prof = self.delay_profile
        t0 = self.t0_ns
        dropped = self.dropped
        while inbox:
            frame, recv_ns = inbox.popleft()
            t = frame.type
            if t == _HELLO:
                self._hello(frame, now_ns)
                continue
            if t == _BYE:
                if frame.boot == self.peer_boot:
                    self.bye_seen = True
                    sup.peer_left = True
                continue
            if frame.boot != self.peer_boot:
                dropped["unknown_boot"] += 1
                continue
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
            kind = self.seq.observe(frame.seq)
            if kind == 0:
                continue  # duplicate
            send_local = frame.send_ns - self.offset_ns
            net = recv_ns - send_local
            emul = 0
            if prof is not None:
                emul = int(prof((recv_ns - t0) * 1e-9) * 1e9)
            self.d_net.append(net * 1e-6)
            if kind < 0:
                continue  # late, too old or a held jump: measured, never used
            self._last_accepted_ns = now_ns
            if len(self.pending) == self.pending.maxlen:
                dropped["pending_full"] += 1
            self.pending.append((recv_ns + emul, send_local, net, emul, pl))
        fresh = 0
        dn = de = dt = math.nan
        pending = self.pending
        values = self.values
        rate = self.rate
        stale_ns = self.stale_ns
        while pending and pending[0][0] <= now_ns:
            rel, send_local, net, emul, pl = pending.popleft()
            total = now_ns - send_local
            self.d_emul.append(emul * 1e-6)
            self.d_total.append(total * 1e-6)
            if rate.add(send_local, float(total)):
                sup.delay_rate(now_ns, rate.rate)
            if total - emul > stale_ns:
                dropped["stale"] += 1  # older than the watchdog: never drives the channel
                continue
            values[:] = pl
            self._held_origin_ns = send_local + emul
            fresh += 1
            dn, de, dt = net * 1e-6, emul * 1e-6, total * 1e-6
        if fresh:
            # the watchdog counts from the sample's origin, not from its release: it trips
            # exactly when the sample in use is older than the watchdog (the age rule)
            sup.remote_fresh(self._held_origin_ns)
        return fresh, dn, de, dt

    def held_age_ms(self, now_ns: int) -> float:
        """Age (ms, emulated delay excluded) of the remote sample held now; NaN before the first."""
        origin = self._held_origin_ns
        return math.nan if origin is None else (now_ns - origin) * 1e-6

    @property
    def rate_abs(self) -> float:
        """The latest measured ``|dT/dt|`` (NaN before the first estimate)."""
        return abs(self.rate.rate) if self.rate.updates else math.nan

    @property
    def unprocessed(self) -> int:
        """Samples received but not yet handled (in the inbox or waiting for their release):
        at the end of a run, those that came after the last step."""
        return sum(1 for f, _ in list(self.inbox) if f.type == _SAMPLES) + len(self.pending)

    # --- summaries --------------------------------------------------------------------

    def delay_summary(self, eps: float, recent: int | None = None) -> dict:
        """The ``delay_ms`` block of stats.json (over the newest ``recent`` samples when given)."""
        def vals(ring):
            return ring.tail(recent) if recent else ring.values()
        return {"network": percentiles(vals(self.d_net)), "emulated": percentiles(vals(self.d_emul), qs=(50,)),
                "total": percentiles(vals(self.d_total)), "rate_abs_max": self.rate.abs_max,
                "samples": self.d_total.n, "eps": eps}
