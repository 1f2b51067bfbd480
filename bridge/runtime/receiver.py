"""The receive side of a site: frames from the link thread to the loop, with
their measured and emulated delays.

The link thread calls :meth:`Receiver.on_frame` for every frame: it decodes,
answers clock pings, feeds clock pongs to the offset estimator and appends
sample frames to a bounded inbox (``deque(maxlen)``: the oldest are dropped,
never blocking). The loop thread calls :meth:`Receiver.release` once per
period: inbox frames go through the checks, the sequence tracker and the
emulated delay line, and the newest sample that is due is released.

Delays: each received sample's network one-way delay is
``recv_ns - (send_ns - offset_ns)`` with ``offset_ns`` = remote clock - local
clock (from the ping/pong estimator); the emulated delay ``profile(t)`` is
added at this receiver: the sample is released to the controller at
``recv_ns + emulated``. The total delay the controller sees is
``release - (send_ns - offset_ns)``: network + emulated + up to one period of
loop quantisation. Its rate ``dT/dt`` is measured from block means
(:class:`~hapbridge.bridge.runtime.stats.DelayRate`); what to do when it
exceeds the observers' bound is the safety supervisor's decision.

Bursts: when several samples are due in one period (after a stall), only the
newest is used; skipping samples only lowers what the channel gives out (a
falling delay, ``dT/dt < 0``), while holding the last value when nothing
arrives is ``dT/dt = 1``, which the observers cover with ``eps = 1``.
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


class Receiver:
    """One site's receive side (see the module docstring).

    Parameters
    ----------
    session : int
        Session id every accepted frame must carry.
    site_id : int
        This site's id (0 master, 1 slave) in the frames it answers with.
    n_values : int
        Values per SAMPLES frame (the remote ports' count).
    sup : SafetySupervisor
        Told about refused samples, fresh samples and delay-rate estimates.
    outbox : Outbox
        Where clock pongs go.
    max_remote_abs : float
        Remote values beyond this magnitude (or non-finite) are refused.
    delay_profile : callable, optional
        ``profile(t_s) -> delay_s``: emulated delay added at this receiver.
    clock_sync : object, optional
        Offset estimator with ``add(t1, t2, t3, t4)`` and ``offset_ns``
        (offset = remote clock - local clock).
    clock : callable
        Monotonic ns clock, used on the link thread (pong send times).
    """

    def __init__(self, *, session: int, site_id: int, n_values: int, sup: SafetySupervisor, outbox: Outbox,
                 max_remote_abs: float, delay_profile: Callable[[float], float] | None = None, clock_sync=None,
                 clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.session = session
        self.site_id = site_id
        self.n_values = n_values
        self.sup = sup
        self.outbox = outbox
        self.max_remote_abs = float(max_remote_abs)
        self.delay_profile = delay_profile
        self.clock_sync = clock_sync
        self.clock = clock
        self.decoder = protocol.Decoder(session=session, max_abs=1e6)
        self.inbox: deque = deque(maxlen=4096)
        self.inbox_dropped = 0
        self.pending: deque = deque(maxlen=8192)
        self.pending_dropped = 0
        self.seq = SeqTracker()
        self.values = [0.0] * n_values
        """The newest released remote sample (held between releases)."""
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

    # --- loop thread ------------------------------------------------------------------

    def release(self, now_ns: int) -> tuple[int, float, float, float]:
        """Move inbox frames to the delay line and release what is due at ``now_ns``.

        Returns
        -------
        fresh : int
            Samples released this period (:attr:`values` holds the newest).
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
                continue  # late (reordered): measured, never used
            if len(self.pending) == self.pending.maxlen:
                self.pending_dropped += 1
            self.pending.append((recv_ns + emul, frame.seq, send_local, net, emul, pl))
        fresh = 0
        dn = de = dt = math.nan
        pending = self.pending
        values = self.values
        rate = self.rate
        while pending and pending[0][0] <= now_ns:
            rel, seq, send_local, net, emul, pl = pending.popleft()
            total = now_ns - send_local
            values[:] = pl
            fresh += 1
            dn, de, dt = net * 1e-6, emul * 1e-6, total * 1e-6
            self.d_emul.append(de)
            self.d_total.append(dt)
            if rate.add(send_local, float(total)):
                sup.delay_rate(now_ns, rate.rate)
        if fresh:
            sup.remote_fresh(now_ns)
        return fresh, dn, de, dt

    @property
    def rate_abs(self) -> float:
        """The latest measured ``|dT/dt|`` (NaN before the first estimate)."""
        return abs(self.rate.rate) if self.rate.updates else math.nan

    # --- summaries --------------------------------------------------------------------

    def delay_summary(self, eps: float) -> dict:
        """The ``delay_ms`` block of stats.json."""
        return {"network": percentiles(self.d_net.values()), "emulated": percentiles(self.d_emul.values(), qs=(50,)),
                "total": percentiles(self.d_total.values()), "rate_abs_max": self.rate.abs_max,
                "samples": self.d_total.n, "eps": eps}
