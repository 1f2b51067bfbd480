"""The receive side of a site: frames from the link thread to the loop, with
their measured and emulated delays, the peer's identity, the pairing and the age rule.

The link thread calls :meth:`Receiver.on_frame` for every frame: it decodes,
answers clock pings and feeds clock pongs to the offset estimator at once (their
timestamps matter), judges every HELLO, and appends the frames the loop must
see -- samples, accepted HELLOs, BYEs, in the order they came -- to a bounded
inbox (``deque(maxlen)``: the oldest are dropped and counted, never blocking).
The loop thread calls :meth:`Receiver.release` once per period and handles
them in order.

Refusals: a HELLO (or a TCP handshake, :meth:`Receiver.check_hello`) is
compared field by field with this site's own (:class:`~hapbridge.bridge.net.protocol.Hello`):
protocol version, authentication, session, channel, role, port layout,
channel parameter, then the agreement digest. Any difference is refused,
counted in :attr:`Receiver.refused` by reason (:data:`REFUSALS`), kept as
:attr:`Receiver.last_refusal` with a sentence that names the difference and
the fix, and recorded once per reason as a ``peer_mismatch`` event; such a
peer never gets or gives a sample. All of that happens on the link thread:
the loop formats nothing for it.

Identity and pairing: a HELLO names the peer's incarnation (its ``boot``) and,
in its header, the incarnation the peer has adopted (``peer_boot``, 0 for
none). A HELLO with a new boot is adopted when there is no peer, when the
current peer has gone quiet (no accepted sample for the watchdog time) or has
said goodbye; while the current peer is still sending, a second incarnation is
refused and counted (``busy``: a forged or misconfigured sender must not take
the channel over). The site is *paired* while the adopted peer names this
site's boot in its HELLOs and samples (:attr:`Receiver.paired`): only then
does it send samples, and only samples addressed to this incarnation
(``peer_boot`` = its boot) from the adopted one are used. A twin that hears a
stream meant for another incarnation drops every sample of it at once
(``not_paired``) and stays in the safe state -- zero remote force, held
position -- until that pairing ends (a BYE, or silence longer than the
watchdog, after which its counterpart adopts it on its next HELLO).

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
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

from hapbridge.bridge.net import protocol
from hapbridge.bridge.runtime.safety import SafetySupervisor
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.stats import DelayRate, Ring, SeqTracker, percentiles
from hapbridge.errors import FrameError, HapbridgeError

DELAY_RING = 600_000
"""Delay samples kept for the summaries (~10 min at 1 kHz)."""

DROP_REASONS = ("unknown_boot", "not_paired", "stale", "inbox_full", "pending_full")
"""Why a received sample was not used (besides duplicates, reordering, too old and held
jumps, which :class:`~hapbridge.bridge.runtime.stats.SeqTracker` counts, and the
supervisor's invalid values), each counted in :attr:`Receiver.dropped`:
``unknown_boot`` from an incarnation this site has not adopted; ``not_paired``
addressed to another incarnation than this site's (its sender is paired elsewhere)."""

MISMATCHES = ("version", "auth", "hello", "session", "channel", "role", "ports", "parameter", "digest")
"""Refusals of a peer configured (or built) differently: the two sites can never pair."""
REFUSALS = (*MISMATCHES, "busy", "paired")
"""Every reason a peer is refused, counted in :attr:`Receiver.refused`: the :data:`MISMATCHES`;
``busy`` a second incarnation while this site's peer is live; ``paired`` the counterpart
has adopted another incarnation (a TCP handshake's answer said so)."""

_SAMPLES, _HELLO, _BYE, _PING, _PONG = (protocol.MsgType.SAMPLES, protocol.MsgType.HELLO, protocol.MsgType.BYE,
                                        protocol.MsgType.PING, protocol.MsgType.PONG)
_NAMED_REJECTIONS = frozenset(("version", "auth", "hello", "session", "channel"))
"""Decoder rejections that say something about a peer's configuration (named, not only counted)."""
_ROLE_OF_BITS = {1: "master", 2: "slave", 3: "master and slave"}


def role_of(bits: int) -> str:
    """``"master"``, ``"slave"`` or ``"master and slave"`` for a HELLO's roles bits."""
    return _ROLE_OF_BITS.get(bits, f"roles 0x{bits:02x}")


class Refusal(NamedTuple):
    """One refused peer: when (ns, this site's clock), why (:data:`REFUSALS`), the sentence
    that names it and the fix, and the refused incarnation (0 when unknown)."""

    t_ns: int
    reason: str
    text: str
    boot: int = 0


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
        Monotonic ns clock, used on the link thread (pong send times, refusal times).
    hello : protocol.Hello, optional
        This site's own HELLO body: a peer's is compared with it (default: a
        ``role`` site that expects ``n_values`` values and sends as many, parameter 0).
    role : {"master", "slave"}
        This site's role.
    source : str
        Where this site's config came from (named in the fixes).
    shared_medium : bool
        The link is a bus every site of the session hears (zenoh): another site of this
        site's own role is then a sighting to report, not a peer that answered.
    """

    def __init__(self, *, session: int, site_id: int, boot: int, channel: int, n_values: int,
                 sup: SafetySupervisor, outbox: Outbox, max_remote_abs: float, stale_ns: int,
                 delay_profile: Callable[[float], float] | None = None, clock_sync=None, key: bytes | None = None,
                 clock: Callable[[], int] = time.perf_counter_ns, hello: protocol.Hello | None = None,
                 role: str = "master", source: str = "the site config", shared_medium: bool = False) -> None:
        self.session = session
        self.site_id = site_id
        self.boot = boot
        self.channel = channel
        self.n_values = n_values
        self.role = role
        self.peer_role = "slave" if role == "master" else "master"
        self.own = hello if hello is not None else protocol.Hello(protocol.ROLE_BITS[role], 0, 0, n_values,
                                                                  n_values, 0.0)
        self.parameter = float(self.own.parameter)
        self.source = source
        self.shared_medium = shared_medium
        self.where: Callable[[], str] = lambda: "the link"
        """Names the peer's address for messages (the daemon sets the link's)."""
        self.refused = {r: 0 for r in REFUSALS}
        self.peer_mismatch = 0
        self.last_refusal: Refusal | None = None
        self._refusal_lock = threading.Lock()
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
        """The adopted peer's incarnation (None before the first HELLO)."""
        self.peer_pairs = 0
        """The incarnation the adopted peer has adopted, as its newest HELLO or sample said (0: none)."""
        self.peer_restarts = 0
        self.boot_rejected = 0
        self.intruder_boot = 0
        """The newest incarnation refused while the peer was live (0: none yet)."""
        self.heard_boot = 0
        self.heard_pairs = 0
        self.heard_ns = 0
        """The newest sample addressed to another incarnation: its sender, the incarnation it
        addressed, when it came (link clock)."""
        self.paired_ns: int | None = None
        """When the site became paired (None while it is not)."""
        self.paired_boot: int | None = None
        """The incarnation it is paired with (None while it is not)."""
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

    @property
    def paired(self) -> bool:
        """The adopted peer has adopted this incarnation too (and has not said goodbye):
        only then are samples sent to it and its samples used."""
        return self.peer_boot is not None and not self.bye_seen and self.peer_pairs == self.boot

    @property
    def adopted(self) -> int:
        """The incarnation this site names as its peer in every frame it sends (0: none)."""
        b = self.peer_boot
        return 0 if b is None or self.bye_seen else b

    # --- refusals (link threads) ------------------------------------------------------

    def check_hello(self, data: bytes, origin: str | None = None, *, answer: bool = False,
                    busy: bool = False) -> str | None:
        """A link's handshake: judge a connection's first frame. None accepts it;
        otherwise the refusal's reason (:data:`REFUSALS`), counted and kept with its
        sentence in :attr:`last_refusal`.

        Parameters
        ----------
        data : bytes
            The first frame.
        origin : str, optional
            The peer's address, for the sentence (default :attr:`where`).
        answer : bool
            ``data`` answers this site's own HELLO (the connecting side): a peer that
            names another incarnation as its adopted one is then refused (``paired``).
        busy : bool
            The link already has a live peer (the listening side): an otherwise good
            HELLO is refused (``busy``).
        """
        where = origin if origin is not None else self.where()
        now = self.clock()
        try:
            frame = protocol.decode(data, None, 1e6, channel=None, key=self.key)
        except FrameError as exc:
            return self._refuse_unreadable(exc, data, where, now)
        if frame.type != _HELLO:
            return self._refuse(now, "hello", f"the first frame from {where} is a {frame.type.name}, not a HELLO: "
                                              "is it a hapbridge site of this version?", frame.boot)
        why = self.mismatch(frame, where)
        if why is not None:
            return self._refuse(now, why[0], why[1], frame.boot)
        h = frame.payload
        if busy:
            mine = f"boot {self.peer_boot:08x}" if self.peer_boot is not None else "another incarnation"
            return self._refuse(now, "busy", f"refused a second {role_of(h.roles)} site at {where} (boot "
                                             f"{frame.boot:08x}): the {self.peer_role} site {mine} is paired with "
                                             "this site and still sending; stop the second one if it is not meant "
                                             "to run", frame.boot)
        if answer and frame.peer_boot not in (0, self.boot):
            return self._refuse(now, "paired", self.paired_elsewhere_text(where, frame.peer_boot), frame.boot)
        return None

    def paired_elsewhere_text(self, where: str, other: int) -> str:
        """The sentence for a counterpart that has adopted another incarnation ``other``."""
        return (f"the {self.peer_role} at {where} is paired with another {self.role}, boot {other:08x}; this site "
                f"stays in the safe state (zero remote force, held position) until that pairing ends (a goodbye, or "
                f"silence longer than the watchdog, {self.stale_ns * 1e-6:g} ms)")

    def mismatch(self, frame, where: str | None = None) -> tuple[str, str] | None:
        """Why a HELLO's sender cannot be this site's peer: ``(reason, sentence)``, or None.

        The fields in the order a user would fix them: session, channel, role, port
        layout, channel parameter, then the agreement digest (what is left).
        """
        where = where if where is not None else self.where()
        h = frame.payload
        if not isinstance(h, protocol.Hello):
            return "hello", f"the peer at {where} sent a {frame.type.name} without a HELLO body"
        src = self.source
        if frame.session != self.session:
            s, m = frame.session, self.session
            return "session", (f"the peer at {where} is in session {s} (0x{s:08x}); this site's session is {m} "
                               f"(0x{m:08x}): set the same session in {src} and in the peer's config")
        if frame.channel != self.channel:
            names = protocol.CHANNEL_NAMES
            return "channel", (f"the peer at {where} runs the {names.get(frame.channel, frame.channel)} channel, "
                               f"this site the {names.get(self.channel, self.channel)} channel: both configs need "
                               f"the same [controller] channel (check {src})")
        own = self.own
        if h.roles & own.roles:
            peer = role_of(h.roles)
            if self.shared_medium:
                return "role", (f"another {peer} site (boot {frame.boot:08x}) says HELLO on {where}; this site is "
                                f"a {role_of(own.roles)} too, and a session has one master site and one slave site: "
                                f"stop the one that should not run, or check role in {src}")
            return "role", (f"the peer at {where} is a {peer} site; this site is a {role_of(own.roles)} too: "
                            f"check role in {src} (one site is the master, the other the slave)")
        if (h.n_masters, h.n_slaves, h.n_values, h.n_expect) != (own.n_masters, own.n_slaves, own.n_expect,
                                                                 own.n_values):
            return "ports", (f"the peer at {where} counts {h.n_masters} master and {h.n_slaves} slave port(s) and "
                             f"sends {h.n_values} value(s) per sample; this site counts {own.n_masters} and "
                             f"{own.n_slaves} and expects {own.n_expect}: both configs must describe the same "
                             f"ports ([[devices]], alpha_v, alpha_f; check {src})")
        if h.parameter != own.parameter:
            return "parameter", (f"the peer at {where} has the channel parameter k_m = {h.parameter:g}, this site "
                                 f"k_m = {own.parameter:g}: set the same controller.k_m on both sites (check {src})")
        if h.digest != own.digest:
            return "digest", (f"the peer at {where} agrees on session, role, ports and parameter but its session "
                              f"agreement differs (digest {h.digest.hex()[:12]}, this site {own.digest.hex()[:12]}): "
                              "run the same hapbridge version on both PCs")
        return None

    def _refuse_unreadable(self, exc: FrameError, data, where: str, now: int) -> str:
        r = exc.reason
        if r == "version" and len(data) > 2:
            return self._refuse(now, "version", f"the peer at {where} speaks protocol version {data[2]}; this site "
                                                f"speaks {protocol.PROTOCOL_VERSION}: install the same hapbridge "
                                                "version on both PCs")
        if r == "auth":
            return self._refuse(now, "auth", f"frames from {where} fail authentication ({exc}): both sites "
                                             "need the same [link] psk_file, or neither")
        if r == "magic":
            return self._refuse(now, "hello", f"the program at {where} is not a hapbridge site (its first bytes are "
                                              "not a frame): check the address and port in [link]")
        return self._refuse(now, "hello", f"the first frame from {where} is unreadable ({exc}): run the "
                                          "same hapbridge version on both PCs")

    def _refuse(self, now_ns: int, reason: str, text: str, boot: int = 0) -> str:
        """Count and keep one refusal (any thread); the first of each reason is an event."""
        with self._refusal_lock:
            self.refused[reason] += 1
            first = self.refused[reason] == 1
            if reason in MISMATCHES:
                self.peer_mismatch += 1
            self.last_refusal = Refusal(int(now_ns), reason, text, boot)
        if first:
            kind = "peer_mismatch" if reason in MISMATCHES else "peer_refused" if reason == "busy" else "peer_elsewhere"
            self.sup.event(now_ns, kind, text)
        return reason

    def _rejected(self, data, exc: FrameError, recv_ns: int) -> None:
        """A frame the decoder refused for a reason that says something about the peer's
        configuration: a HELLO of another session or channel is judged, so the refusal
        names the difference; a frame of another version or key is named as such."""
        if exc.reason in ("session", "channel"):
            try:
                frame = protocol.decode(data, None, 1e6, channel=None, key=self.key)
            except FrameError:
                return
            if frame.type == _HELLO:
                why = self.mismatch(frame)
                if why is not None:
                    self._refuse(recv_ns, why[0], why[1], frame.boot)
            return
        self._refuse_unreadable(exc, data, self.where(), recv_ns)

    # --- link thread ------------------------------------------------------------------

    def on_frame(self, data: bytes, recv_ns: int) -> None:
        """Link handler: decode and route one frame (never raises, never blocks)."""
        if self.on_link_thread is not None:
            first, self.on_link_thread = self.on_link_thread, None
            first()
        frame = self.decoder.feed(data)
        if frame is None:
            err = self.decoder.last_error
            if err is not None and err.reason in _NAMED_REJECTIONS:
                self._rejected(data, err, recv_ns)
            return
        t = frame.type
        if t == _PING:
            # t3 is taken by the sender thread just before the bytes leave, so
            # the time spent in the outbox is not mistaken for path asymmetry.
            clock, site_id, boot, key, adopted = self.clock, self.site_id, self.boot, self.key, self.adopted
            self.outbox.put(lambda: protocol.encode(protocol.pong(frame, site_id, 0, recv_ns, clock(), boot=boot,
                                                                  peer_boot=adopted), key=key))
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
            elif t == _HELLO or t == _BYE:
                why = self.mismatch(frame)
                if why is not None:
                    if t == _HELLO:
                        self._refuse(recv_ns, why[0], why[1], frame.boot)
                    return
            if len(self.inbox) == self.inbox.maxlen:
                self.dropped["inbox_full"] += 1
            self.inbox.append((frame, recv_ns))

    # --- loop thread ------------------------------------------------------------------

    def _hello(self, frame, now_ns: int) -> None:
        """An accepted HELLO (judged on the link thread): adopt, follow or refuse its sender."""
        self.hello_seen = True
        boot = frame.boot
        if boot == self.peer_boot:
            self.peer_pairs = frame.peer_boot
            if self.bye_seen:  # the same incarnation after a goodbye: it is back
                self.bye_seen = False
                self.sup.peer_left = False
            return
        quiet = self._last_accepted_ns is None or now_ns - self._last_accepted_ns > self.stale_ns
        if self.peer_boot is not None and not (quiet or self.bye_seen):
            self.boot_rejected += 1
            with self._refusal_lock:  # link threads count the other reasons
                self.refused["busy"] += 1
            self.intruder_boot = boot
            if self.boot_rejected == 1:
                self.sup.event(now_ns, "peer_refused", f"a second {self.peer_role} site (boot {boot:08x}) said "
                                                       f"HELLO: the {self.peer_role} site boot {self.peer_boot:08x} "
                                                       "is paired with this site and still sending; stop the second "
                                                       "one if it is not meant to run")
            return
        if self.peer_boot is not None:
            self.peer_restarts += 1
            self.sup.event(now_ns, "peer_restart", f"boot {boot:08x} (was {self.peer_boot:08x}): tracking starts "
                                                   "again")
        self.peer_boot = boot
        self.peer_pairs = frame.peer_boot
        self._last_accepted_ns = now_ns  # a new peer is live from its HELLO: a third one waits a watchdog time
        self.bye_seen = False
        self.sup.peer_left = False
        self.seq.reset()
        self.pending.clear()
        self.rate.reset()
        if self.clock_sync is not None:
            self.clock_sync.reset()  # the offset in use stays until a new exchange replaces it
        if self.on_new_peer is not None:
            self.on_new_peer(now_ns)

    def _bye(self, frame) -> bool:
        """A BYE: True when it is the adopted peer's (it has left: the pairing ends)."""
        if frame.boot != self.peer_boot:
            return False
        self.bye_seen = True
        self.sup.peer_left = True
        return True

    def _pairing(self, now_ns: int) -> None:
        """The pairing may have changed this period: record when one starts (with whom: a
        new incarnation may be paired at once, when it had adopted this site before) or ends."""
        b = self.peer_boot
        now_with = b if self.paired else None
        if now_with == self.paired_boot:
            return
        self.paired_boot = now_with
        if now_with is not None:
            self.paired_ns = now_ns
            self.sup.event(now_ns, "paired", f"{b:08x}")
            return
        self.paired_ns = None
        if not self.bye_seen and b is not None and self.peer_pairs not in (0, self.boot):
            self.sup.event(now_ns, "unpaired", f"the {self.peer_role} site boot {b:08x} paired with another "
                                               f"{self.role}, boot {self.peer_pairs:08x}")
        # otherwise a goodbye (the supervisor's peer_left event says it) or a new incarnation
        # adopted (its peer_restart event; it pairs in a round trip)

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
        me = self.boot
        identity = False  # a frame this period may have changed the pairing
        while inbox:
            frame, recv_ns = inbox.popleft()
            t = frame.type
            if t == _HELLO:
                self._hello(frame, now_ns)
                identity = True
                continue
            if t == _BYE:
                identity = self._bye(frame) or identity
                continue
            if frame.peer_boot != me:  # addressed to another incarnation: its sender is paired elsewhere
                dropped["not_paired"] += 1
                self.heard_boot, self.heard_pairs, self.heard_ns = frame.boot, frame.peer_boot, recv_ns
                if frame.boot == self.peer_boot and self.peer_pairs != frame.peer_boot:
                    self.peer_pairs = frame.peer_boot
                    identity = True
                continue
            if frame.boot != self.peer_boot:
                dropped["unknown_boot"] += 1
                continue
            if self.peer_pairs != me:  # its samples name this site: the pairing is mutual
                self.peer_pairs = me
                identity = True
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
        if identity:
            self._pairing(now_ns)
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
