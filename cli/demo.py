"""``hapbridge demo --out DIR``: the two-site demo on point-mass doubles.

Starts the master site and the slave site as two OS processes
(:mod:`hapbridge.bridge.launch`) on loopback: two masters held by operator
models (spring-damper hands following sines), two slaves against a wall,
switching TDPC with all weights 0.5, over zenoh (the default link) or TCP, with an
optional emulated delay in both directions. After the duration it stops both
with ``hapbridge stop`` (their control sockets), runs the audit, and prints a
short summary. Writes ``DIR/master/``, ``DIR/slave/`` (each ``stats.json``,
``records.arrow``, ``run.rrd``, the site config used) and ``DIR/audit.json``.

Exit status: 0 when the audit says the run was passive, 1 when it says it was
not; a site that failed gives the site's own status (3 device, 4 link, 5
runtime, 6 outputs), two sites that never connected 4 (docs/lab.md).

Example::

    hapbridge demo --out out/demo --duration 10 --link tcp --delay-ms 50
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hapbridge.bridge.launch import LINKS, SiteProcess, control_socket_of, site_configs, wait_connected
from hapbridge.bridge.net.links import DEFAULT_LINK
from hapbridge.cli.audit import exit_status
from hapbridge.errors import ConfigError, LinkError, SiteExitError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds of teleoperation (default 10)")
    p.add_argument("--link", choices=LINKS, default=DEFAULT_LINK, help=f"link between the sites (default {DEFAULT_LINK})")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="MS", help="emulated delay each way (default 0)")
    p.add_argument("--rerun", default="save", choices=("off", "save", "spawn", "connect", "serve"),
                   help="rerun sink of both sites (default save: run.rrd per site)")



def main(out: Path, *, duration_s: float = 10.0, link: str = DEFAULT_LINK, delay_ms: float = 0.0,
         rerun: str = "save", quiet: bool = False, watchdog_ms: float = 100.0, overrides: dict | None = None) -> dict:
    """Run the demo (see the module docstring) and return the audit result plus both stats.

    ``overrides``: ``{"master": {...}, "slave": {...}}`` tables merged into each site's
    config (:func:`hapbridge.bridge.launch.site_configs`).

    Raises
    ------
    SiteExitError
        A site ended with an error (its status is the exit status).
    LinkError
        The two sites did not connect.
    """
    if not (duration_s > 0 and duration_s <= 3600):
        raise ConfigError("--duration", duration_s, "must be > 0 and <= 3600 s")
    out = Path(out).resolve()
    m_cfg, s_cfg = site_configs(out, link=link, delay_ms=delay_ms, rerun=rerun, watchdog_ms=watchdog_ms,
                                overrides=overrides)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    say(f"demo: starting the master and slave sites ({link}, emulated delay {delay_ms:g} ms each way) -> {out}")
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
    from hapbridge.analysis.audit import audit
    from hapbridge.outputs import write_json

    result, t_s, energy = audit(out / "master", out / "slave")
    write_json(out / "audit.json", result)
    import numpy as np

    np.savez_compressed(out / "audit_energy.npz", t_s=t_s, energy_j=energy)
    stats = {r: json.loads((out / r / "stats.json").read_text()) for r in ("master", "slave")}
    if not quiet:
        for r in ("master", "slave"):
            st = stats[r]
            d, lp = st["delay_ms"], st["loop"]
            print(f"  {r:6s}: {lp['steps']} steps, period error p50/p99/max "
                  f"{_f(lp['period_error_us']['p50'])}/{_f(lp['period_error_us']['p99'])}/{_f(lp['period_error_us']['max'])} us, "
                  f"overruns {lp['overruns']}; delay received network p50 {_f(d['network']['p50'])} ms, "
                  f"emulated {_f(d['emulated']['p50'])} ms, total p50/p99 {_f(d['total']['p50'])}/{_f(d['total']['p99'])} ms; "
                  f"watchdog trips {st['safety']['watchdog_trips']}")
        print(f"  channel energy E(t): min {result['channel_energy_min_j']:.4g} J, final {result['channel_energy_final_j']:.4g} J "
              f"-> {'passive' if result['passive'] else 'NOT passive'}; clock offset {result['clock_offset_us']:.1f} us")
        sensed = [q for q in result["ports"] if q.get("measured_force_recorded") and
                  (q["sensor_valid_steps"] or q["sensor_missing_steps"])]
        if sensed:
            print("  measured contact force: " + ", ".join(
                f"{q['site']} {q['port']} max {_f(q['measured_force_max_abs_n'])} N"
                f" ({q['sensor_missing_steps']} sensor-missing steps)" for q in sensed))
        print(f"demo: wrote {out / 'master'}, {out / 'slave'}, {out / 'audit.json'}")
    return {"audit": result, "stats": stats}



def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"



def run(args: argparse.Namespace) -> int:
    result = main(args.out, duration_s=args.duration, link=args.link, delay_ms=args.delay_ms, rerun=args.rerun)
    return exit_status(result["audit"])
