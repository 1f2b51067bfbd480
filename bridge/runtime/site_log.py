"""What happens to a site, said in its log: every change of state, and why there is no peer.

The loop thread only records: the safety supervisor's events (bounded), the
receiver's pairing and refusals, the link's newest outcome. A :class:`SiteLog`
thread reads them a few times a second and turns them into log lines at INFO
(a change for the better) or WARNING (for the worse) -- on standard error, in
``daemon.log`` and in the journal alike, since they go through the ``hapbridge``
logger (:mod:`hapbridge.logs`):

- every new event, one line each (:data:`EVENT_LINES`): paired with the peer
  (its role, address and boot), the pairing ended, the peer restarted, said
  goodbye or went quiet (the watchdog) and the safe state, the recovery, loop
  stalls, the delay-rate policy acting, a peer refused and why, device faults;
  at most one line per kind per :data:`MIN_INTERVAL_S`, the rest counted into
  the next line of that kind (or a last line at the end);
- the clock offset, once, when it is first estimated;
- while the site is not paired, *why* (:meth:`SiteLog.story`): the endpoint
  tried and the newest outcome (connection refused, unreachable, not a
  hapbridge site, refused at the handshake and for what: session, role,
  channel, ports), with the fix in the same line, the way ``hapbridge check``
  phrases it. A reason is said once it has lasted :data:`GRACE_S` (a healthy
  pair pairs in less), a new reason likewise, and the same reason is repeated
  while it lasts after :data:`REPEAT_S` (10, 20, 40 s, then every minute). ``hapbridge status``
  shows the same sentence.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

MIN_INTERVAL_S = 1.0
"""Lines of one event kind at most this often; the others are counted into the next."""
GRACE_S = 1.0
"""A reason for having no peer is said once it has lasted this long (a healthy pair pairs in ~0.1 s)."""
REPEAT_S = (10.0, 20.0, 40.0, 60.0)
"""Gaps between repeats of the same "no peer" reason (the last one repeats)."""
RECENT_S = 5.0
"""A refusal this recent still explains why there is no peer (HELLOs come every second)."""
CONNECT_FAILURES = frozenset(("refused", "timeout", "unreachable", "unresolved", "error", "closed", "not_hapbridge",
                              "silent", "pending_limit"))
"""Outcomes of a TCP link's newest attempt that say why by themselves."""

_WARN, _INFO = logging.WARNING, logging.INFO

EVENT_LINES: dict[str, tuple[int, str]] = {
    "start": (_INFO, "started: {detail}; boot {boot}, session {session}"),
    "paired": (_INFO, "paired with the {peer} site at {where} (boot {detail}): its samples drive this site's "
                      "devices now"),
    "unpaired": (_WARN, "the pairing ended ({detail}): safe state ({safe})"),
    "peer_restart": (_INFO, "a new {peer} incarnation is adopted (a restart, or a second site taking over): "
                            "{detail}"),
    "peer_left": (_WARN, "the {peer} site said goodbye: safe state ({safe})"),
    "watchdog_trip": (_WARN, "the {peer} site went quiet: {detail} (watchdog_ms = {watchdog_ms:g}): safe state "
                             "({safe})"),
    "watchdog_recover": (_INFO, "fresh samples from the {peer} site again: leaving the safe state (ramp-in over "
                                "{ramp_ms:g} ms)"),
    "loop_stall": (_WARN, "this site's loop stalled: {detail}"),
    "stall_recover": (_INFO, "after the stall: {detail}"),
    "delay_rate": (_WARN, "delay-rate policy (safety.on_delay_rate = {policy}): {detail}"),
    "peer_mismatch": (_WARN, "peer refused: {detail}"),
    "peer_refused": (_WARN, "peer refused: {detail}"),
    "device_fault": (_WARN, "device fault, its command ramps to zero: {detail}"),
    "nonfinite_input": (_WARN, "a non-finite reading, never used: {detail}"),
    "remote_invalid": (_WARN, "a remote sample refused: {detail}"),
    "device_recover": (_INFO, "device back: {detail}"),
    "sensor_missing": (_WARN, "force sensor reading missing: {detail}"),
    "estop": (_INFO, "stopped ({detail}): every force zeroed"),
    "shutdown": (_INFO, "stopping: {detail}"),
}
"""Event kind -> (level, line). Kinds not listed (``recording_failed``: the monitor logs it
as an error itself) are not repeated here."""

SAFE_TEXT = {"master": "zero remote force: the masters feel only their local damping",
             "slave": "the slaves hold their position"}


class SiteLog(threading.Thread):
    """Logs a site's changes of state, off the loop thread (see the module docstring).

    Parameters
    ----------
    site : Site
    link : Link
        For the peer's address and the link's newest outcome.
    period_s : float
        How often the thread looks.
    clock : callable
        The clock of the site's events (``time.perf_counter_ns`` in a daemon).
    logger : logging.Logger
    """

    def __init__(self, site, link, *, period_s: float = 0.1, clock: Callable[[], int] = time.perf_counter_ns,
                 logger: logging.Logger = log) -> None:
        super().__init__(name="hapbridge-site-log", daemon=True)
        self.site = site
        self.link = link
        self.period_s = float(period_s)
        self.clock = clock
        self.log = logger
        self._stop_event = threading.Event()
        self._cursor = 0
        self._last_line_ns: dict[str, int] = {}
        self._held: dict[str, int] = {}
        self._offset_said = False
        self._t0_ns: int | None = None
        self._unpaired_since_ns: int | None = None
        self._story_key: tuple | None = None
        self._story_said_ns: int | None = None
        self._repeats = 0
        self._said_refusal: tuple[str, int] | None = None
        self._candidate: tuple = (None, 0)
        cfg = site.cfg
        self._ctx = {"peer": site.receiver.peer_role, "role": site.role, "boot": f"{site.boot:08x}",
                     "session": site.session, "safe": SAFE_TEXT[site.role], "watchdog_ms": cfg.safety.watchdog_ms,
                     "ramp_ms": cfg.safety.ramp_ms, "policy": cfg.safety.on_delay_rate}

    # --- the thread -------------------------------------------------------------------

    def run(self) -> None:
        while not self._stop_event.wait(self.period_s):
            try:
                self.tick(self.clock())
            except Exception as exc:  # noqa: BLE001 - the log must never stop a run
                self.log.error("the site log failed (the run goes on): %s: %s", type(exc).__name__, exc)
                return

    def finish(self) -> None:
        """Stop the thread, say the events left and what was held back."""
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout=2.0)
        self._events()
        for kind, n in sorted(self._held.items()):
            if n:
                self.log.log(EVENT_LINES[kind][0], "%d more %s event(s) in the last second", n, kind)
        self._held.clear()

    def tick(self, now_ns: int) -> None:
        """One look: new events, the clock offset, the peer (a fake clock drives it in tests)."""
        if self._t0_ns is None:
            self._t0_ns = now_ns
        self._events(now_ns)
        self._clock_offset()
        self._peer(now_ns)

    # --- events -----------------------------------------------------------------------

    def _events(self, now_ns: int | None = None) -> None:
        events = self.site.sup.events
        n = len(events)
        while self._cursor < n:
            t, kind, detail = events[self._cursor]
            self._cursor += 1
            line = EVENT_LINES.get(kind)
            if line is None:
                continue
            last = self._last_line_ns.get(kind)
            if now_ns is not None and last is not None and t - last < MIN_INTERVAL_S * 1e9:
                self._held[kind] = self._held.get(kind, 0) + 1
                continue
            self._last_line_ns[kind] = t
            text = line[1].format(detail=detail, where=self.link.where(), **self._ctx)
            if kind in ("peer_mismatch", "peer_refused"):
                self._said_refusal = (detail, t)  # the "no peer" line need not say it again at once
            held = self._held.pop(kind, 0)
            if held:
                text += f" ({held} more {kind} event(s) since the last line)"
            self.log.log(line[0], "%s", text)

    def _clock_offset(self) -> None:
        rx = self.site.receiver
        if self._offset_said or not rx.offset_valid:
            return
        self._offset_said = True
        cs = rx.clock_sync
        unc = getattr(cs, "uncertainty_ns", None)
        extra = f" (uncertainty {unc * 1e-3:.1f} us)" if unc is not None else ""
        self.log.info("clock offset to the %s site first estimated: %+.1f us%s", rx.peer_role, rx.offset_ns * 1e-3,
                      extra)

    # --- why there is no peer ------------------------------------------------------------

    def _peer(self, now_ns: int) -> None:
        rx = self.site.receiver
        if rx.paired:
            self._unpaired_since_ns = None
            self._story_key, self._candidate = None, (None, 0)
            return
        if self._unpaired_since_ns is None:
            self._unpaired_since_ns = now_ns
        key, text = self.story(now_ns)
        if key == ("paired",):  # paired in between
            return
        if key != self._candidate[0]:
            self._candidate = (key, now_ns)  # a reason is said once it has lasted GRACE_S (pairing takes less)
        if key == self._story_key:
            gap = REPEAT_S[min(self._repeats, len(REPEAT_S) - 1)]
            if now_ns - self._story_said_ns >= gap * 1e9:
                self._story_said_ns = now_ns
                self._repeats += 1
                waited = (now_ns - self._unpaired_since_ns) * 1e-9
                self.log.warning("no peer for %.0f s: %s", waited, text)
            return
        if now_ns - self._candidate[1] < GRACE_S * 1e9:
            return
        self._story_key, self._story_said_ns, self._repeats = key, now_ns, 0
        said = self._said_refusal
        if said is None or said[0] != text or now_ns - said[1] > RECENT_S * 1e9:
            self.log.warning("no peer: %s", text)

    def story(self, now_ns: int | None = None) -> tuple[tuple, str]:
        """``(key, sentence)``: the site's peer as things stand, and why there is none.

        The key changes when the reason does (not with counts or times).
        """
        now_ns = self.clock() if now_ns is None else now_ns
        site, link = self.site, self.link
        rx = site.receiver
        peer, src = rx.peer_role, rx.source
        where = link.where()
        if rx.paired:
            return ("paired",), f"paired with the {peer} site at {where}, boot {rx.peer_boot:08x}"
        other = 0
        if rx.peer_boot is not None and not rx.bye_seen and rx.peer_pairs not in (0, rx.boot):
            other = rx.peer_pairs
        elif rx.heard_ns and now_ns - rx.heard_ns < RECENT_S * 1e9 and rx.heard_pairs not in (0, rx.boot):
            other = rx.heard_pairs
        ref = rx.last_refusal
        if ref is not None and ref.reason == "paired" and now_ns - ref.t_ns < RECENT_S * 1e9:
            return ("elsewhere",), ref.text
        if other:
            return ("elsewhere",), rx.paired_elsewhere_text(where, other)
        diag = link.diagnosis()
        outcome, since = diag.get("outcome"), diag.get("since_ns")
        newer_failure = (outcome in CONNECT_FAILURES and since is not None and ref is not None
                         and since > ref.t_ns)
        if ref is not None and now_ns - ref.t_ns < RECENT_S * 1e9 and not newer_failure:
            return ("refused", ref.reason), ref.text
        if rx.bye_seen and rx.peer_boot is not None and outcome not in CONNECT_FAILURES:
            return ("bye",), (f"the {peer} site (boot {rx.peer_boot:08x}) said goodbye; waiting for it, or a new "
                              f"one, to start")
        if rx.peer_boot is not None and not rx.bye_seen:
            return ("adopting",), (f"the {peer} site at {where} (boot {rx.peer_boot:08x}) has not adopted this "
                                   "site yet")
        if "side" in diag:
            return self._tcp_story(diag, peer, src)
        if "prefix" in diag:
            return self._zenoh_story(diag, peer, src, now_ns)
        return ("waiting",), f"no {peer} site has said HELLO on {where} yet"

    def _tcp_story(self, d: dict, peer: str, src: str) -> tuple[tuple, str]:
        ep, outcome, detail = d["endpoint"], d.get("outcome"), d.get("detail", "")
        origin = d.get("origin") or ep
        if d["side"] == "connect":
            tries = f"{d['attempts']} attempt(s), the next in {d['retry_s']:g} s"
            host, _, port = ep.rpartition(":")
            texts = {
                "refused": f"connection refused at {ep} ({tries}): no site listens there; is the {peer} site started, "
                           f"and is [link] connect its listen address? (`hapbridge check --config {src}`)",
                "timeout": f"{ep} does not answer ({detail}; {tries}): is the address right, and does a firewall let "
                           f"TCP port {port} through? (`nc -vz {host} {port}`)",
                "unreachable": f"{ep} is unreachable ({detail}; {tries}): check the address in [link] connect of "
                               f"{src} and the network",
                "unresolved": f"{ep}: {detail} ({tries}): check the address in [link] connect of {src}",
                "error": f"connecting to {ep} failed ({detail}; {tries})",
                "closed": f"the program at {ep} closed the connection without a HELLO ({tries}): is it a hapbridge "
                          f"{peer} site of this version? (check the port in [link] connect of {src})",
                "not_hapbridge": f"the program at {ep} is not a hapbridge site: it {detail} ({tries}); check the "
                                 f"port in [link] connect of {src}",
                "lost": f"the connection to the {peer} site at {origin} ended; reconnecting to {ep} ({tries})",
                "adopted": f"connected to the {peer} site at {ep}; waiting for its HELLO",
            }
            return ("tcp", outcome), texts.get(outcome, f"connecting to {ep} ({tries})")
        if not d.get("incoming"):
            return ("tcp", "nobody"), (f"listening on {ep}; no site has connected yet: start the {peer} site with "
                                       f"[link] connect = \"{ep}\" (or check the address it connects to)")
        texts = {
            "silent": f"listening on {ep}; the newest connection, from {origin}, {detail} (not a hapbridge site?)",
            "closed": f"listening on {ep}; the newest connection, from {origin}, {detail}",
            "not_hapbridge": f"listening on {ep}; the program at {origin} {detail}: is something else pointed at "
                             "this port?",
            "lost": f"listening on {ep}; the {peer} site at {origin} disconnected",
            "adopted": f"connected to the {peer} site at {origin}; waiting for its HELLO",
        }
        return ("tcp", outcome), texts.get(outcome, f"listening on {ep}; no {peer} site has connected")

    def _zenoh_story(self, d: dict, peer: str, src: str, now_ns: int) -> tuple[tuple, str]:
        prefix = d["prefix"]
        ns, sess = prefix.split("/")[1], self.site.session
        waited = (now_ns - (self._unpaired_since_ns or now_ns)) * 1e-9
        if not d["links"]:
            if d["connect"]:
                eps = ", ".join(d["connect"])
                what = "the zenoh router" if d["mode"] == "client" else f"the {peer} site"
                return ("zenoh", "unreachable"), (f"no zenoh session reachable at {eps} yet (zenoh keeps retrying): "
                                                  f"is {what} started, and does it listen there? (`hapbridge check "
                                                  f"--config {src}`)")
            eps = ", ".join(d["listen"])
            return ("zenoh", "nobody"), (f"listening on {eps}; no zenoh peer has connected yet: start the {peer} "
                                         f"site with [link] connect = [\"{eps}\"]")
        links = ", ".join(d["links"])
        if d["peer_token"]:
            return ("zenoh", "silent"), (f"the {peer} site's zenoh session is up ({links}) but it has not said a HELLO "
                                         "this site accepts: is it a hapbridge site of this version?")
        others = d.get("others") or []
        if others:
            seen = "; ".join(f"a {r} site of session {s} (hapbridge/{n}/{s:08x})" for n, s, r in others[:3])
            return ("zenoh", "other_session"), (
                f"no {peer} site on {prefix} (session {sess}, namespace {ns}) after {waited:.0f} s; in sight: {seen}: "
                f"set the same session and [link] namespace in {src} and the peer's config")
        return ("zenoh", "no_site"), (f"zenoh is connected ({links}) but no {peer} site answers on {prefix} after "
                                      f"{waited:.0f} s: is the peer's session the same ({sess} here), and its "
                                      f"[link] namespace ({ns} here)? (check {src})")
