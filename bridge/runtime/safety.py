"""The safety supervisor of one site: the remote-sample watchdog, device and law faults,
the delay-rate policy, e-stop, the ramps between them and the counts of clamped commands.

Safe state: remote signals are treated as absent. The supervisor does
not replace the controller; it scales the *remote inputs* of every port by a
gain ``g`` that ramps linearly between 1 (normal) and 0 (safe) over ``ramp_ns``:

- master port: ``f_mc -> g f_mc``; with ``f_mc = 0`` the master PO is negative
  for any motion and the switching PC (3.42) becomes a damper ``b v_m``, so the
  person feels only local damping;
- slave port: ``v_sc -> g v_sc``; the slave controller then holds its command
  position (its PD on ``x_cmd``), so the slave holds position.

Because ``g`` ramps, the forces never step when the link goes or comes back.
A device whose reading is non-finite or out of range is faulted on its own:
its command ramps from the last good command to zero (``device_gain``), the bad
reading never reaches a controller or the wire, and it recovers after
``recover_samples`` consecutive good readings with a ramp-in.

Everything takes the time ``now_ns`` as an argument (no clock inside), so it is
tested in loop periods on a fake clock. Events are ``(t_ns, kind, detail)``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hapbridge.bridge.config import SafetyConfig


class Ramp:
    """A value moving linearly toward a target at ``1 / ramp_ns`` per ns, within [0, 1].

    Parameters
    ----------
    ramp_ns : int
        Time for a full 0 -> 1 or 1 -> 0 move.
    value : float
        Start value.
    max_step_ns : int, optional
        One update advances the ramp by at most this much time, however long
        since the previous one (after a stall the ramp goes on from where it
        was, one loop period per update, instead of jumping to its target).
    """

    def __init__(self, ramp_ns: int, value: float = 0.0, max_step_ns: int | None = None) -> None:
        if ramp_ns <= 0:
            raise ValueError("ramp_ns must be > 0")
        self.ramp_ns = int(ramp_ns)
        self.value = float(value)
        self.target = float(value)
        self.max_step_ns = max_step_ns
        self._t_ns: int | None = None

    def update(self, now_ns: int) -> float:
        """Advance to ``now_ns`` and return the value."""
        if self._t_ns is None:
            self._t_ns = now_ns
        dt = now_ns - self._t_ns
        self._t_ns = now_ns
        if self.max_step_ns is not None and dt > self.max_step_ns:
            dt = self.max_step_ns
        if dt > 0 and self.value != self.target:
            step = dt / self.ramp_ns
            if self.value < self.target:
                self.value = min(self.target, self.value + step)
            else:
                self.value = max(self.target, self.value - step)
        return self.value


class SafetySupervisor:
    """Watchdog, device faults, e-stop and their ramps for one site.

    Parameters
    ----------
    n_ports : int
        Local ports (devices).
    safety : SafetyConfig
        The site's ``[safety]`` table: ``watchdog_ms`` (the remote sample in use older
        than this, by its send time -> safe state), ``ramp_ms`` (every transition),
        ``recover_samples`` (consecutive good readings that end a device fault) and
        ``on_delay_rate`` (:data:`~hapbridge.bridge.config.DELAY_RATE_ACTIONS`: what a
        measured ``|dT/dt|`` above ``eps`` does; ``refuse`` sets :attr:`stop_reason`).
    eps : float
        The observers' delay-rate bound (``eps >= |dT/dt|``, (3.39)/(3.40); inf where the
        channel has none).
    period_ns : int, optional
        The loop period: every ramp moves by at most one period's worth per
        update (see :class:`Ramp`).
    max_events : int
        Events kept (the count goes on beyond it).

    Notes
    -----
    Call :meth:`update` once per loop period, after :meth:`remote_fresh` for the
    samples released in that period: the trip then happens in the first period
    whose time exceeds ``last_fresh + watchdog_ns``, i.e. within one period of
    the timeout.
    """

    def __init__(self, n_ports: int, safety: SafetyConfig, *, eps: float, period_ns: int | None = None,
                 max_events: int = 10000) -> None:
        self.watchdog_ns = int(safety.watchdog_ms * 1e6)
        self.ramp_ns = ramp_ns = int(safety.ramp_ms * 1e6)
        self.recover_samples = int(safety.recover_samples)
        self.remote = Ramp(ramp_ns, 0.0, period_ns)  # starts safe: nothing received yet
        self.devices = [Ramp(ramp_ns, 1.0, period_ns) for _ in range(n_ports)]
        self.loop_stalls = 0
        self.stall_max_ms = 0.0
        self._stall_hold_ns: int | None = None  # after a stall: safe until then at least
        self.shutting_down = False
        self.faulted = [False] * n_ports
        self._good = [0] * n_ports
        self.last_fresh_ns: int | None = None
        self.tripped = False
        self.ever_connected = False
        self.estopped = False
        self.peer_left = False  # the remote site sent BYE: its silence is not a fault
        self.eps = float(eps)
        self.on_delay_rate = safety.on_delay_rate
        self.rate_exceeded = False
        self.forced_safe = False  # delay rate above eps with on_delay_rate = "safe"
        self.stop_reason: str | None = None  # set when a rule refuses to go on (the daemon stops)
        self.watchdog_trips = 0
        self.device_faults = 0
        self.nonfinite_inputs = 0
        self.nonfinite_commands = 0  # law outputs that were not finite (never commanded)
        self.remote_invalid = 0
        self.force_clamps = 0
        self.force_slew_limited = 0  # commands the slew limit cut
        self.sensor_missing = 0  # samples whose attached force sensor gave no valid value
        self.sensor_missing_per_port = [0] * n_ports
        self._sensor_missing_now = [False] * n_ports
        self.events: list[tuple[int, str, str]] = []
        self.n_events = 0
        self.max_events = max_events

    # --- events -----------------------------------------------------------------

    def event(self, now_ns: int, kind: str, detail: str = "") -> None:
        """Record a timestamped safety event."""
        self.n_events += 1
        if len(self.events) < self.max_events:
            self.events.append((int(now_ns), kind, detail))

    # --- remote side --------------------------------------------------------------

    def remote_fresh(self, origin_ns: int) -> None:
        """A fresh, valid remote sample was released to the controller; ``origin_ns`` is
        when it was sent (local clock, emulated delay added): the watchdog trips when the
        sample in use gets older than ``watchdog_ns``."""
        if self.last_fresh_ns is None or origin_ns > self.last_fresh_ns:
            self.last_fresh_ns = origin_ns
        self.ever_connected = True

    def remote_bad(self, now_ns: int, detail: str, *, nonfinite: bool) -> None:
        """A remote sample was refused (non-finite or out of range); it is treated as absent."""
        self.remote_invalid += 1
        if nonfinite:
            self.nonfinite_inputs += 1
        self.event(now_ns, "nonfinite_input" if nonfinite else "remote_invalid", detail)

    def delay_rate(self, now_ns: int, rate: float) -> None:
        """A new estimate of the delay rate ``dT/dt``: apply the ``on_delay_rate`` policy."""
        if abs(rate) > self.eps:
            if not self.rate_exceeded:
                self.rate_exceeded = True
                self.event(now_ns, "delay_rate", f"|dT/dt| = {abs(rate):.3g} > eps = {self.eps} ({self.on_delay_rate})")
                if self.on_delay_rate == "safe":
                    self.forced_safe = True
                elif self.on_delay_rate == "refuse":
                    self.stop_reason = "delay rate above eps (on_delay_rate = refuse)"
        elif self.rate_exceeded:
            self.rate_exceeded = False
            if self.on_delay_rate == "safe":
                self.forced_safe = False

    def loop_stall(self, now_ns: int, gap_ns: int) -> None:
        """This site's own loop did not step for ``gap_ns`` (the process was stopped or
        starved): a fault. The remote signals are ramped out, and they come back with a
        ramp-in only after fresh samples have flowed again for a whole ramp time."""
        self.loop_stalls += 1
        self.stall_max_ms = max(self.stall_max_ms, gap_ns * 1e-6)
        self.event(now_ns, "loop_stall", f"no loop step for {gap_ns * 1e-6:.1f} ms; safe state, then recovery")
        self._stall_hold_ns = now_ns + self.ramp_ns

    def begin_shutdown(self, now_ns: int) -> None:
        """Ramp every force out (a stop that is not an emergency): remote gain and every
        device's gain go to 0 over the ramp time."""
        if not self.shutting_down:
            self.shutting_down = True
            self.event(now_ns, "shutdown", "ramping every force out")
        for ramp in self.devices:
            ramp.update(now_ns)
            ramp.target = 0.0

    @property
    def forces_out(self) -> bool:
        """Every remote and device gain has reached 0 (after :meth:`begin_shutdown`)."""
        return self.remote.value == 0.0 and all(r.value == 0.0 for r in self.devices)

    def update(self, now_ns: int) -> float:
        """Run the watchdog for this period and return the remote gain ``g`` in [0, 1]."""
        if self._stall_hold_ns is not None and now_ns >= self._stall_hold_ns and self.last_fresh_ns is not None \
                and self.last_fresh_ns >= self._stall_hold_ns - self.ramp_ns:
            self._stall_hold_ns = None  # fresh samples since the stall, for a ramp time: it may recover
            self.event(now_ns, "stall_recover", "fresh remote samples for a ramp time since the stall; ramping in")
        stale = self.last_fresh_ns is None or now_ns - self.last_fresh_ns > self.watchdog_ns
        if stale and not self.tripped and self.ever_connected:
            self.tripped = True
            if self.peer_left:
                self.event(now_ns, "peer_left", "the remote site said goodbye; safe state")
            else:
                self.watchdog_trips += 1
                self.event(now_ns, "watchdog_trip",
                           f"the newest remote sample is {(now_ns - self.last_fresh_ns) * 1e-6:.1f} ms old")
        elif not stale and self.tripped:
            self.tripped = False
            self.event(now_ns, "watchdog_recover", "fresh remote samples again; ramping in")
        safe = stale or self.estopped or self.forced_safe or self.shutting_down or self._stall_hold_ns is not None
        self.remote.update(now_ns)
        self.remote.target = 0.0 if safe else 1.0
        return self.remote.update(now_ns)

    @property
    def safe(self) -> bool:
        """True while remote signals are (being) ramped out."""
        return self.remote.target == 0.0

    # --- devices --------------------------------------------------------------------

    def device_bad(self, port: int, now_ns: int, detail: str, *, nonfinite: bool) -> None:
        """The reading of ``port`` is unusable (non-finite, out of range, gone)."""
        if nonfinite:
            self.nonfinite_inputs += 1
        self._fault(port, now_ns, "nonfinite_input" if nonfinite else "device_fault", detail)

    def law_bad(self, port: int, now_ns: int, detail: str) -> None:
        """A law gave ``port`` a non-finite command: it is never commanded; the port is faulted as
        for a bad reading (its command ramps out from the last good one) and recovers the same way."""
        self.nonfinite_commands += 1
        self._fault(port, now_ns, "nonfinite_command", detail)

    def _fault(self, port: int, now_ns: int, kind: str, detail: str) -> None:
        self._good[port] = 0
        if not self.faulted[port]:
            self.faulted[port] = True
            self.device_faults += 1
            self.event(now_ns, kind, f"port {port}: {detail}")
        self.devices[port].update(now_ns)  # time before the change ramps toward the old target
        self.devices[port].target = 0.0

    def device_good(self, port: int, now_ns: int) -> bool:
        """The reading of ``port`` is valid. Returns True when the port just recovered
        (the caller resets its controller before using it)."""
        if not self.faulted[port]:
            return False
        self._good[port] += 1
        if self._good[port] >= self.recover_samples:
            self.faulted[port] = False
            self.devices[port].update(now_ns)
            if not self.shutting_down:
                self.devices[port].target = 1.0
            self.event(now_ns, "device_recover", f"port {port}: {self.recover_samples} good readings; ramping in")
            return True
        return False

    def device_gain(self, port: int, now_ns: int) -> float:
        """The ramp gain of ``port``'s command (1 normal, 0 faulted)."""
        return self.devices[port].update(now_ns)

    # --- force sensors -----------------------------------------------------------------

    def sensor_missing_sample(self, port: int, now_ns: int, detail: str) -> None:
        """``port``'s attached force sensor gave no valid value in this sample.

        The measured force is monitoring only, so this is counted (and logged as a
        ``sensor_missing`` event when it starts) but does not change the safe state.
        """
        self.sensor_missing += 1
        self.sensor_missing_per_port[port] += 1
        if not self._sensor_missing_now[port]:
            self._sensor_missing_now[port] = True
            self.event(now_ns, "sensor_missing", f"port {port}: {detail}")

    def sensor_ok(self, port: int) -> None:
        """``port``'s force sensor gave a valid value (ends a missing stretch)."""
        self._sensor_missing_now[port] = False

    # --- e-stop ---------------------------------------------------------------------

    def estop(self, now_ns: int, reason: str) -> None:
        if not self.estopped:
            self.estopped = True
            self.event(now_ns, "estop", reason)

    def summary(self, t0_ns: int = 0) -> dict:
        """The ``safety`` block of stats.json (event times in s since ``t0_ns``)."""
        return {
            "watchdog_trips": self.watchdog_trips,
            "nonfinite_inputs": self.nonfinite_inputs,
            "nonfinite_commands": self.nonfinite_commands,
            "device_faults": self.device_faults,
            "remote_invalid": self.remote_invalid,
            "force_clamps": self.force_clamps,
            "force_slew_limited": self.force_slew_limited,
            "loop_stalls": self.loop_stalls,
            "loop_stall_max_ms": self.stall_max_ms,
            "sensor_missing": self.sensor_missing,
            "sensor_missing_per_port": list(self.sensor_missing_per_port),
            "events_total": self.n_events,
            "events": [{"t_s": (t - t0_ns) * 1e-9, "t_ns": t, "kind": k, "detail": d} for t, k, d in self.events],
        }


def limit_for(config_limit_n: float, spec_limit_n: float) -> float:
    """The force limit a device gets: ``min(config limit, device spec)``."""
    if not math.isfinite(spec_limit_n) or spec_limit_n <= 0:
        return float(config_limit_n)
    return float(min(config_limit_n, spec_limit_n))
