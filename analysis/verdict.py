"""Verdicts: one line at the end of a run saying whether it met its invariants and
which warnings a user should read, each with the threshold it was judged against.

Everything here reads the dicts the commands already write, after the run: a site's
``stats.json`` (``hapbridge run``), a pair's ``audit.json`` with both sites' stats
(``hapbridge demo``, ``hapbridge audit``), a scenario's ``summary.json``
(``hapbridge sim``). Nothing runs in the 1 kHz loop or inside a runner, and a key an
older file lacks is simply not judged.

Invariants (a broken one makes the verdict FAIL):

- TDPC pair: passive, ``E(t) = E_m(t) + E_s(t) >= -`` :data:`~hapbridge.analysis.audit.ENERGY_TOL_J`
  (docs/tdpc.md); both records complete.
- ARC pair: bounded (no non-finite value in either site's channel columns); the
  force prediction not delayed, ``|force_prediction_lag_ms| <=`` :data:`PREDICTION_LAG_MAX_MS`.
- Scenarios: the same per channel (a TDPC scenario without PCs, ``controller = "none"``,
  claims no passivity: its energy is reported, not judged); the mobile scenarios bounded
  and their constraints held (:data:`CONSTRAINT_VIOLATION_MAX`).
- One site alone (``hapbridge run``) cannot be judged passive: the channel energy needs
  both sites' records (``hapbridge audit``); its verdict is its clean stop and its warnings.

Warnings (the run met its invariants, but read these): watchdog trips and loop stalls
(any: each is a safe-state episode), overruns above :data:`OVERRUN_FRACTION_MAX` of the
steps, a period-error p99 above :data:`PERIOD_ERROR_P99_FRACTION` of the period, a
device within :data:`NEAR_LIMIT_FRACTION` of its position or force limit, refused
non-finite readings, device faults, missing sensor readings, clamped forces, lost
samples above :data:`LINK_LOSS_FRACTION_MAX`, a delay rate above ``eps``, recording
problems, no peer at all, the start-up warnings.

Example::

    from hapbridge.analysis.verdict import tdpc_pair
    v = tdpc_pair(audit_result, {"master": master_stats, "slave": slave_stats})
    print(v.line())   # verdict: PASS: passive (E(t) min 1.29e-15 J >= -1e-09 J), ...; no warnings
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

from hapbridge.analysis.audit import ENERGY_TOL_J
from hapbridge.bridge.config import DeviceConfig, SafetyConfig

OVERRUN_FRACTION_MAX = 0.01
"""Overruns above 1 % of a site's steps are worth reading (the demo has a few per 10 000)."""
PERIOD_ERROR_P99_FRACTION = 0.25
"""A period-error p99 above a quarter of the period: the loop is late often enough to show."""
NEAR_LIMIT_FRACTION = 0.9
"""A device is *near* its position or force limit from 90 % of it: one step more and the
position limit puts the port in the safe state, the force limit clamps."""
LINK_LOSS_FRACTION_MAX = 0.01
"""Lost samples above 1 % of those received."""
PREDICTION_LAG_MAX_MS = 5.0
"""ARC: the prediction's lag behind the force the master's own motion meets must stay
within 5 loop periods (it is ~0 by design; the link delay is 500 ms)."""
CONSTRAINT_VIOLATION_MAX = 1e-6
"""Mobile scenarios: the grasp constraints held to within this (the solver's own error)."""
DEFAULT_MAX_POSITION_M = SafetyConfig.max_position_m
"""``safety.max_position_m``'s default, what a site would apply to a scenario's devices."""
DEFAULT_MAX_FORCE_N = DeviceConfig.max_force_n
"""``devices[].max_force_n``'s default."""


@dataclass
class Verdict:
    """What a run met, what it broke, what to read.

    Attributes
    ----------
    met, failed : list of str
        Invariants, each with its value and threshold.
    warnings : list of str
        What a user should read, each with the threshold it was judged against.
    """

    met: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failed

    def line(self) -> str:
        """``verdict: PASS: <invariants met>; <n> warning(s): ...`` in one line."""
        head = "verdict: " + ("PASS" if self.passed else "FAIL")
        body = "; ".join(self.failed + self.met) or "no invariant to judge"
        tail = (f"{len(self.warnings)} warning(s) to read: " + "; ".join(self.warnings)) if self.warnings \
            else "no warnings"
        return f"{head}: {body} -- {tail}"


# --- one site's stats.json ------------------------------------------------------------------


def site_warnings(stats: dict, role: str | None = None) -> list[str]:
    """The warnings of one site's ``stats.json`` (see the module docstring), prefixed by its role."""
    if not stats:
        return []
    who = role or stats.get("role") or "site"
    out: list[str] = []
    loop, safety, link = stats.get("loop") or {}, stats.get("safety") or {}, stats.get("link") or {}
    limits = stats.get("limits") or {}
    steps = loop.get("steps") or 0

    def count(d: dict, key: str) -> int:
        v = d.get(key)
        return int(v) if isinstance(v, (int, float)) and math.isfinite(v) else 0

    trips = count(safety, "watchdog_trips")
    if trips:
        wd = limits.get("watchdog_ms")
        out.append(f"{who} watchdog tripped {trips}x (threshold 0: each is a safe-state episode"
                   + (f", no sample for {wd:g} ms" if isinstance(wd, (int, float)) else "") + ")")
    stalls = count(safety, "loop_stalls")
    if stalls:
        longest = safety.get("loop_stall_max_ms")
        out.append(f"{who} loop stalled {stalls}x" + (f", longest {longest:.0f} ms" if isinstance(longest, (int, float))
                                                       else "") + " (threshold 0: the process was stopped or starved)")
    overruns = count(loop, "overruns")
    if steps and overruns > OVERRUN_FRACTION_MAX * steps:
        out.append(f"{who} overran {overruns} of {steps} steps ({100 * overruns / steps:.2g} %, threshold "
                   f"{100 * OVERRUN_FRACTION_MAX:g} %)")
    p99 = (loop.get("period_error_us") or {}).get("p99")
    rate = loop.get("rate_hz")
    if isinstance(p99, (int, float)) and isinstance(rate, (int, float)) and rate > 0:
        bound_us = PERIOD_ERROR_P99_FRACTION * 1e6 / rate
        if p99 > bound_us:
            out.append(f"{who} period error p99 {p99:.0f} us (threshold {bound_us:.0f} us, a quarter period)")
    for key, what in (("nonfinite_inputs", "non-finite readings refused"), ("device_faults", "device faults"),
                      ("remote_invalid", "invalid remote samples refused"),
                      ("sensor_missing", "steps without a force-sensor reading"),
                      ("force_clamps", "commands clamped at the force limit")):
        n = count(safety, key)
        if n:
            out.append(f"{who}: {n} {what} (threshold 0)")
    out += near_limits(stats, who)
    if steps and link and count(link, "samples_received") == 0:
        out.append(f"{who} received no sample from its peer: it ran in the safe state all along (no peer)")
    received = count(link, "samples_received")
    lost = count(link, "lost")
    if received and lost > LINK_LOSS_FRACTION_MAX * received:
        out.append(f"{who} lost {lost} samples of {received + lost} ({100 * lost / (received + lost):.2g} %, "
                   f"threshold {100 * LINK_LOSS_FRACTION_MAX:g} %)")
    for key, what in (("peer_refused", "frames of a refused peer"), ("peer_mismatch", "frames of a mismatched peer")):
        n = count(link, key)
        if n:
            out.append(f"{who}: {n} {what} (threshold 0)")
    delay = stats.get("delay_ms") or {}
    rate_max, eps = delay.get("rate_abs_max"), delay.get("eps")
    if isinstance(rate_max, (int, float)) and isinstance(eps, (int, float)) and math.isfinite(eps) and rate_max > eps:
        out.append(f"{who} delay rate |dT/dt| reached {rate_max:.3g}, above controller.eps = {eps:g} (the observers "
                   "assume |dT/dt| <= eps)")
    if loop.get("recording_error"):
        out.append(f"{who} recording stopped: {loop['recording_error']}")
    dropped, skipped = count(loop, "records_dropped"), count(loop, "rerun_chunks_skipped")
    if dropped:
        out.append(f"{who}: {dropped} record rows dropped (threshold 0)")
    if skipped:
        out.append(f"{who}: {skipped} chunks left out of run.rrd (records.arrow has them; threshold 0)")
    started = [w for w in stats.get("warnings") or [] if isinstance(w, str)]
    if started:
        out.append(f"{who}: {len(started)} start-up warning(s) in its log, the first: {_clip(started[0])}")
    return out


def near_limits(stats: dict, who: str) -> list[str]:
    """A device within :data:`NEAR_LIMIT_FRACTION` of its position or force limit, from a
    site's ``records_abs_max`` (the largest |value| of each record column over the run)
    and its ``limits``; nothing when either is absent (an older stats.json)."""
    peak, limits = stats.get("records_abs_max"), stats.get("limits")
    if not isinstance(peak, dict) or not isinstance(limits, dict):
        return []
    out = []
    names = limits.get("devices") or []
    x_lim, f_lims = limits.get("max_position_m"), limits.get("force_limit_n") or []
    for i, (x, f) in enumerate(device_peaks(peak, len(f_lims))):
        name = names[i] if i < len(names) else f"port {i}"
        if x is not None and isinstance(x_lim, (int, float)) and x >= NEAR_LIMIT_FRACTION * x_lim:
            out.append(f"{who} {name} reached {x:.3g} m, {100 * x / x_lim:.0f} % of its position limit {x_lim:g} m "
                       f"(safety.max_position_m; flagged from {100 * NEAR_LIMIT_FRACTION:g} %)")
        f_lim = f_lims[i] if i < len(f_lims) else None
        if f is not None and isinstance(f_lim, (int, float)) and f_lim > 0 and f >= NEAR_LIMIT_FRACTION * f_lim:
            out.append(f"{who} {name} commanded {f:.3g} N, {100 * f / f_lim:.0f} % of its force limit {f_lim:.3g} N "
                       f"(flagged from {100 * NEAR_LIMIT_FRACTION:g} %)")
    return out


def limit_fractions(stats: dict) -> tuple[float, float] | None:
    """The largest fraction of its position limit and of its force limit any of a site's
    devices reached (from ``records_abs_max`` and ``limits``); None when not recorded."""
    peak, limits = stats.get("records_abs_max"), stats.get("limits")
    if not isinstance(peak, dict) or not isinstance(limits, dict):
        return None
    x_lim, f_lims = limits.get("max_position_m"), limits.get("force_limit_n") or []
    fx = ff = 0.0
    peaks = device_peaks(peak, len(f_lims))
    for (x, f), f_lim in zip(peaks, f_lims):
        if x is not None and isinstance(x_lim, (int, float)) and x_lim > 0:
            fx = max(fx, x / x_lim)
        if f is not None and isinstance(f_lim, (int, float)) and f_lim > 0:
            ff = max(ff, f / f_lim)
    return (fx, ff) if peaks else None


def _limits_met(v: Verdict, stats_list: list[dict]) -> None:
    """One invariant line when every device stayed below :data:`NEAR_LIMIT_FRACTION` of its limits."""
    fr = [f for f in (limit_fractions(st) for st in stats_list if st) if f is not None]
    if fr and not any(max(f) >= NEAR_LIMIT_FRACTION for f in fr):
        v.met.append(f"devices within their limits (peak {100 * max(f[0] for f in fr):.2g} % of the position limit, "
                     f"{100 * max(f[1] for f in fr):.2g} % of the force limit; flagged from "
                     f"{100 * NEAR_LIMIT_FRACTION:g} %)")


def device_peaks(peak: dict, n_devices: int) -> list[tuple[float | None, float | None]]:
    """``(max |position| m, max |command| N)`` per device from the record columns: a TDPC
    port's ``pos_m[i]`` / ``cmd_n[i]``, the ARC master's ``x_m<k>_m`` / ``cmd<k>_n`` (its
    axes, one device)."""
    def top(pattern: str) -> float | None:
        vals = [v for k, v in peak.items() if re.fullmatch(pattern, k) and isinstance(v, (int, float))]
        return max(vals) if vals else None

    if any(k.startswith("pos_m[") for k in peak):
        return [(top(re.escape(f"pos_m[{i}]")), top(re.escape(f"cmd_n[{i}]"))) for i in range(n_devices)]
    if n_devices == 1 and any(re.fullmatch(r"x_m\d+_m", k) for k in peak):
        return [(top(r"x_m\d+_m"), top(r"cmd\d+_n"))]
    return []


def site_run(stats: dict) -> Verdict:
    """The verdict of one site's run (``hapbridge run``, after a clean stop)."""
    v = Verdict(warnings=site_warnings(stats))
    reason = stats.get("stop_reason") or "?"
    if stats.get("error"):
        v.failed.append(f"the loop stopped on {_clip(stats['error'])}")
    else:
        v.met.append(f"stopped cleanly (stop: {reason}), forces ramped out")
    _limits_met(v, [stats])
    v.met.append("passivity not judged on one site (it needs both records: hapbridge audit MASTER_DIR SLAVE_DIR)")
    return v


# --- a pair: audit.json with both sites' stats ---------------------------------------------------


def tdpc_pair(audit: dict, stats: dict[str, dict] | None = None) -> Verdict:
    """A TDPC pair: passivity of the channel (:func:`hapbridge.analysis.audit.audit`) and
    both sites' warnings."""
    v = Verdict()
    e_min, tol = audit.get("channel_energy_min_j"), audit.get("tolerance_j", ENERGY_TOL_J)
    known = isinstance(e_min, (int, float))
    passive = audit.get("passive", e_min >= -tol if known else None)
    if passive is True:
        v.met.append(f"passive (E(t) min {e_min:.3g} J >= -{tol:g} J)" if known else "passive")
    elif passive is False:
        at = audit.get("channel_energy_min_t_s")
        v.failed.append(f"NOT passive (E(t) min {e_min:.3g} J < -{tol:g} J"
                        + (f" at t = {at:.3g} s" if isinstance(at, (int, float)) else "") + ")" if known
                        else "NOT passive")
    _pair_sites(v, stats)
    return v


def arc_pair(audit: dict, stats: dict[str, dict] | None = None) -> Verdict:
    """An ARC pair: bounded, the force prediction not delayed
    (:func:`hapbridge.analysis.arc_audit.audit_arc`) and both sites' warnings (from
    ``stats`` when given, else from the audit's own copy of the safety counters)."""
    v = Verdict()
    sites = audit.get("sites") or {}
    bad = {r: s.get("nonfinite_steps") for r, s in sites.items() if s.get("nonfinite_steps")}
    if bad:
        v.failed.append("NOT bounded (non-finite values: " + ", ".join(f"{r} {n} steps" for r, n in bad.items()) + ")")
    elif sites:
        v.met.append("bounded (no non-finite value in either site's records)")
    _prediction_lag(v, audit)
    if stats:
        _pair_sites(v, stats)
    else:
        for role, s in sites.items():
            v.warnings += site_warnings({"role": role, "loop": s.get("loop"), "safety": s.get("safety")})
    return v


def _pair_sites(v: Verdict, stats: dict[str, dict] | None) -> None:
    for role in ("master", "slave"):
        st = (stats or {}).get(role) or {}
        if st and (st.get("complete") is False or st.get("error")):
            v.failed.append(f"{role} records incomplete ({_clip(st.get('error') or 'its daemon did not finish')})")
        v.warnings += site_warnings(st, role)
    _limits_met(v, [(stats or {}).get(r) or {} for r in ("master", "slave")])


def _prediction_lag(v: Verdict, result: dict) -> None:
    lag = result.get("force_prediction_lag_ms")
    if isinstance(lag, (int, float)):
        text = f"{lag:.3g} ms, |lag| {'<=' if abs(lag) <= PREDICTION_LAG_MAX_MS else '>'} {PREDICTION_LAG_MAX_MS:g} ms"
        if abs(lag) <= PREDICTION_LAG_MAX_MS:
            v.met.append(f"force prediction not delayed (lag {text})")
        else:
            v.failed.append(f"force prediction DELAYED (lag {text})")
    elif "force_prediction_lag_ms" in result:
        note = (result.get("lag_notes") or {}).get("force_prediction_lag_ms", "no single lag")
        v.warnings.append(f"the prediction lag could not be judged: {_clip(note)}")


# --- a scenario's summary.json ---------------------------------------------------------------------


def scenario(summary: dict) -> Verdict:
    """The verdict of ``hapbridge sim``, by the summary's channel (TDPC, ARC, mobile)."""
    if "channel_energy_min_j" in summary:
        v = _tdpc_scenario(summary)
    elif "theta_e_true" in summary:
        v = _arc_scenario(summary)
    else:
        v = _mobile_scenario(summary)
    v.warnings += [_clip(w) for w in summary.get("warnings") or [] if isinstance(w, str)]
    return v


def _tdpc_scenario(s: dict) -> Verdict:
    v = Verdict()
    e_min = s["channel_energy_min_j"]
    if s.get("controller") == "none":
        v.met.append(f"no PCs (controller none): passivity not claimed, E(t) min {e_min:.3g} J")
    elif e_min >= -ENERGY_TOL_J:
        v.met.append(f"passive (E(t) min {e_min:.3g} J >= -{ENERGY_TOL_J:g} J)")
    else:
        v.failed.append(f"NOT passive (E(t) min {e_min:.3g} J < -{ENERGY_TOL_J:g} J)")
    _nonfinite(v, s.get("nonfinite_values", 0), s.get("first_nonfinite_s"))
    if not s.get("nonfinite_values"):
        v.met.append("bounded (every recorded value finite)")
    if s.get("nonfinite_commands_refused"):
        v.warnings.append(f"{s['nonfinite_commands_refused']} non-finite commands refused (zero force applied)")
    w = s.get("weights") or {}
    said = any("aggregate" in str(x) for x in s.get("warnings") or [])  # the runner's own warning says it
    if w.get("per_port_ok") is False and not said:
        v.warnings.append("weights meet only the thesis' aggregate condition (3.36), not the per-port one")
    for group, key, word in (("masters", "position_final_m", "ends at"), ("slaves", "position_max_m", "reaches")):
        for i, port in enumerate(s.get(group) or []):
            x = port.get(key)
            if isinstance(x, (int, float)) and abs(x) >= NEAR_LIMIT_FRACTION * DEFAULT_MAX_POSITION_M:
                v.warnings.append(f"{group[:-1]} {i} {word} {x:.3g} m, {100 * abs(x) / DEFAULT_MAX_POSITION_M:.0f} % "
                                  f"of the {DEFAULT_MAX_POSITION_M:g} m position limit a site applies "
                                  f"(safety.max_position_m; flagged from {100 * NEAR_LIMIT_FRACTION:g} %)")
    for i, port in enumerate(s.get("masters") or []):
        f = port.get("displayed_force_peak_n")
        if isinstance(f, (int, float)) and f >= NEAR_LIMIT_FRACTION * DEFAULT_MAX_FORCE_N:
            v.warnings.append(f"master {i} displays up to {f:.3g} N, {100 * f / DEFAULT_MAX_FORCE_N:.0f} % of the "
                              f"{DEFAULT_MAX_FORCE_N:g} N force limit a site applies (devices[].max_force_n)")
    return v


def _arc_scenario(s: dict) -> Verdict:
    v = Verdict()
    if s.get("bounded") is False or s.get("failure"):
        at = s.get("failed_at_s")
        v.failed.append("NOT bounded" + (f" from t = {at:.3g} s" if isinstance(at, (int, float)) else "")
                        + (f": {_clip(s['failure'])}" if s.get("failure") else "")
                        + (f" (bounds {s['bounds']})" if s.get("bounds") else ""))
    elif "bounded" in s:
        b = s.get("bounds") or {}
        v.met.append("bounded (" + ("within the scenario's bounds: " + ", ".join(f"{k} {val:g}" for k, val in b.items())
                                    if b else "every signal finite") + ")")
    if not v.failed:
        _nonfinite(v, s.get("nonfinite_steps", 0), None)
    _prediction_lag(v, s)
    if s.get("theta_e_within_bounds") is False:
        v.warnings.append("the environment estimate left its projection bounds")
    return v


def _mobile_scenario(s: dict) -> Verdict:
    v = Verdict()
    if s.get("stopped_early"):
        v.failed.append(f"NOT bounded: stopped early ({_clip(s['stopped_early'])})")
    _nonfinite(v, s.get("nonfinite_values", 0), None)
    if not v.failed:
        v.met.append("bounded (every value finite, ran to the end)")
    c = s.get("constraint_violation_max")
    if isinstance(c, (int, float)):
        if c <= CONSTRAINT_VIOLATION_MAX:
            v.met.append(f"grasp constraints held (max violation {c:.2g} <= {CONSTRAINT_VIOLATION_MAX:g})")
        else:
            v.failed.append(f"grasp constraints BROKEN (max violation {c:.2g} > {CONSTRAINT_VIOLATION_MAX:g})")
    return v


def _nonfinite(v: Verdict, n, first_s) -> None:
    if n:
        v.failed.append(f"NOT bounded ({n} non-finite values"
                        + (f", the first at t = {first_s:.3g} s" if isinstance(first_s, (int, float)) else "") + ")")


def _clip(text: Any, limit: int = 120) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


__all__ = ["Verdict", "arc_pair", "device_peaks", "near_limits", "scenario", "site_run", "site_warnings", "tdpc_pair"]
