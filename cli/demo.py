"""``hapbridge demo --out DIR``: the two-site demo on simulated devices.

Starts the master site and the slave site as two OS processes
(:mod:`hapbridge.bridge.launch`) on loopback, over zenoh (the default link) or
TCP, with an emulated delay in both directions. After the duration it stops
both with ``hapbridge stop`` (their control sockets), runs the audit of the
channel, and prints a short summary. Writes ``DIR/master/``, ``DIR/slave/``
(each ``stats.json``, ``records.arrow``, ``run.rrd``, the site config used) and
``DIR/audit.json``.

``--channel tdpc`` (the default, ``make demo``): two masters held by operator
models (spring-damper hands following sines), two slaves against a wall,
switching TDPC with all weights 0.5, no emulated delay by default; the audit is
the passivity certificate (:mod:`hapbridge.analysis.audit`, also
``DIR/audit_energy.npz``).

``--channel arc`` (thesis chapter 7, ``configs/arc_*.toml``): the master-arm
double with a simulated operator, and the simulated team of three mobile
manipulators holding an object against the environment; 500 ms emulated each
way by default. The audit (:mod:`hapbridge.analysis.arc_audit`) shows the
master's force prediction across the real link: its lag behind the force the
master's motion meets (~0), its lead over the slave's actual force against the
measured forward delay, the received force one backward delay late, the
parameter and tracking errors and each site's loop timing. Its metrics start
10 s after the master's first step (the estimator's transient), and the lags
need long records (a probe band of 0.1-1.5 Hz; the slave's force carries the
loop jitter), so the ARC demo runs 40 s by default: 30 s analysed
(docs/arc_bridge.md, "Audit and demo": with 10 s analysed the lead was not a single lag in
two runs of two on a loaded 2-core machine).

It ends with the verdict (:mod:`hapbridge.analysis.verdict`: the invariants met or
broken, the warnings to read with their thresholds), the files written and the
command that opens both sites' recordings in one viewer (``hapbridge view DIR``).

Exit status: 0 when the verdict passes (TDPC: the run was passive; ARC: no
non-finite value in either site's records and the force prediction not delayed),
1 when it does not; a site that failed gives the site's own status (3 device, 4 link, 5
runtime, 6 outputs), two sites that never connected 4 (docs/lab.md).

Example::

    hapbridge demo --out out/demo --duration 10 --link tcp --delay-ms 50
    hapbridge demo --channel arc --out out/arc --link tcp
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hapbridge.bridge.launch import CHANNELS, LINKS, SiteProcess, control_socket_of, site_configs, wait_connected
from hapbridge.bridge.net.links import DEFAULT_LINK
from hapbridge.cli.audit import verdict_of
from hapbridge.cli.view import closing_lines
from hapbridge.errors import RESULT_FAILED, ConfigError, LinkError, SiteExitError

DEFAULT_DURATION_S = {"tdpc": 10.0, "arc": 40.0}
"""Seconds of teleoperation per channel: the ARC audit reads its metrics after a 10 s transient."""
DEFAULT_DELAY_MS = {"tdpc": 0.0, "arc": 500.0}
"""Emulated delay each way per channel: section 7.3's 0.5 s for ARC."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--channel", choices=tuple(CHANNELS), default="tdpc",
                   help="tdpc (default: passivity on point-mass doubles) or arc (chapter 7: force prediction)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds of teleoperation (default 10 for tdpc, 40 for arc)")
    p.add_argument("--link", choices=LINKS, default=DEFAULT_LINK, help=f"link between the sites (default {DEFAULT_LINK})")
    p.add_argument("--delay-ms", type=float, default=None, metavar="MS",
                   help="emulated delay each way (default 0 for tdpc, 500 for arc)")
    p.add_argument("--rerun", default="save", choices=("off", "save", "spawn", "connect", "serve"),
                   help="rerun sink of both sites (default save: run.rrd per site)")


def main(out: Path, *, channel: str = "tdpc", duration_s: float | None = None, link: str = DEFAULT_LINK,
         delay_ms: float | None = None, rerun: str = "save", quiet: bool = False, watchdog_ms: float = 100.0,
         overrides: dict | None = None) -> dict:
    """Run the demo (see the module docstring) and return the audit result plus both stats.

    ``overrides``: ``{"master": {...}, "slave": {...}}`` tables merged into each site's
    config (:func:`hapbridge.bridge.launch.site_configs`), for tests and benchmarks.

    Raises
    ------
    SiteExitError
        A site ended with an error (its status is the exit status).
    LinkError
        The two sites did not connect.
    """
    if channel not in CHANNELS:
        raise ConfigError("--channel", channel, f"must be one of {list(CHANNELS)}")
    duration_s = DEFAULT_DURATION_S[channel] if duration_s is None else duration_s
    delay_ms = DEFAULT_DELAY_MS[channel] if delay_ms is None else delay_ms
    if not (duration_s > 0 and duration_s <= 3600):
        raise ConfigError("--duration", duration_s, "must be > 0 and <= 3600 s")
    out = Path(out).resolve()
    m_cfg, s_cfg = site_configs(out, link=link, delay_ms=delay_ms, rerun=rerun, watchdog_ms=watchdog_ms,
                                overrides=overrides, channel=channel)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    say(f"demo: starting the {channel} master and slave sites ({link}, emulated delay {delay_ms:g} ms each way) "
        f"-> {out}")
    master = SiteProcess(m_cfg, out / "master", control_socket_of(m_cfg))
    slave = SiteProcess(s_cfg, out / "slave", control_socket_of(s_cfg))
    sites = [master, slave]
    try:
        if not wait_connected(sites, 30.0):
            for s in sites:
                s.stop()
            codes = [s.wait(10.0) for s in sites]
            logs = f"logs:\n--- master\n{master.log_text()}\n--- slave\n{slave.log_text()}"
            failed = [c for c in codes if c != 0]
            if failed:
                raise SiteExitError(f"a site exited with {failed[0]} before the two connected (exit codes {codes}); "
                                    + logs, failed[0])
            raise LinkError(f"the two sites did not connect within 30 s (exit codes {codes}); " + logs)
        say(f"demo: connected; teleoperating for {duration_s:g} s")
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            if any(s.proc.poll() is not None for s in sites):
                break
            time.sleep(min(0.2, max(0.0, t_end - time.monotonic())))
    finally:
        master.stop()
        slave.stop()
        codes = [s.wait(20.0) for s in sites]
    if codes != [0, 0]:
        first = next(c for c in codes if c != 0)
        raise SiteExitError(f"a site exited with {codes}; logs:\n--- master\n{master.log_text()}\n--- slave\n"
                            f"{slave.log_text()}", first)
    stats = {r: json.loads((out / r / "stats.json").read_text()) for r in ("master", "slave")}
    if channel == "arc":
        result = _arc_audit(out, say)
    else:
        result = _tdpc_audit(out, stats, say)
    judged = verdict_of(result, stats)
    say(judged.line())
    for line in closing_lines(out, ["master.toml", "slave.toml", "audit.json", "audit_energy.npz"],
                              sites=("master", "slave")):
        say(line)
    return {"audit": result, "stats": stats, "verdict": judged}


def _tdpc_audit(out: Path, stats: dict, say) -> dict:
    import numpy as np

    from hapbridge.analysis.audit import audit
    from hapbridge.outputs import write_json

    result, t_s, energy = audit(out / "master", out / "slave")
    write_json(out / "audit.json", result)
    np.savez_compressed(out / "audit_energy.npz", t_s=t_s, energy_j=energy)
    for r in ("master", "slave"):
        st = stats[r]
        d, lp = st["delay_ms"], st["loop"]
        delay = (f"delay received network p50 {_f(d['network']['p50'])} ms, emulated {_f(d['emulated']['p50'])} ms, "
                 f"total p50/p99 {_f(d['total']['p50'])}/{_f(d['total']['p99'])} ms" if d["total"]["p50"] is not None
                 else "no remote sample received (no delay to measure)")
        say(f"  {r:6s}: {lp['steps']} steps, period error p50/p99/max "
            f"{_f(lp['period_error_us']['p50'])}/{_f(lp['period_error_us']['p99'])}/{_f(lp['period_error_us']['max'])} us, "
            f"overruns {lp['overruns']}; {delay}; watchdog trips {st['safety']['watchdog_trips']}")
    say(f"  channel energy E(t): min {result['channel_energy_min_j']:.4g} J, final {result['channel_energy_final_j']:.4g} J "
        f"-> {'passive' if result['passive'] else 'NOT passive'}; clock offset {result['clock_offset_us']:.1f} us")
    sensed = [q for q in result["ports"] if q.get("measured_force_recorded") and
              (q["sensor_valid_steps"] or q["sensor_missing_steps"])]
    if sensed:
        say("  measured contact force: " + ", ".join(
            f"{q['site']} {q['port']} max {_f(q['measured_force_max_abs_n'])} N"
            f" ({q['sensor_missing_steps']} sensor-missing steps)" for q in sensed))
    return result


def _arc_audit(out: Path, say) -> dict:
    from hapbridge.analysis.arc_audit import audit_arc, summary_lines
    from hapbridge.outputs import write_json

    result = audit_arc(out / "master", out / "slave")
    write_json(out / "audit.json", result)
    for line in summary_lines(result):
        say(f"  {line}")
    return result


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def run(args: argparse.Namespace) -> int:
    result = main(args.out, channel=args.channel, duration_s=args.duration, link=args.link, delay_ms=args.delay_ms,
                  rerun=args.rerun)
    judged = result.get("verdict") or verdict_of(result["audit"], result.get("stats"))
    return 0 if judged.passed else RESULT_FAILED
