"""Loop timing and watchdog reaction of the two-site daemon.

1. Loop timing: the master and slave sites as two OS processes (point-mass
   doubles + switching TDPC + TCP link + rerun recording), 60 s (quick: 5 s);
   per site the period error p50/p99/max (lateness of each step's start
   against its absolute deadline) and the overrun rate (steps starting more
   than one period late).
2. Watchdog reaction: in a second run the slave process is frozen (SIGSTOP)
   for 0.3 s, 10 times (quick: 3); for every cut the master's reaction time
   is the time from its last fresh remote sample to its watchdog trip
   (target <= watchdog + 2 ms), and the time until the remote force it
   displays is zero (watchdog + ramp + a period).

Run: ``python -m bench.run loop`` (``--quick`` for the short version).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from hapbridge.bridge import launch
from hapbridge.cli import demo

WATCHDOG_MS = 50.0


def _loop_timing(out: Path, duration_s: float) -> dict:
    result = demo.main(out, duration_s=duration_s, link="tcp", rerun="save", quiet=True, watchdog_ms=1000.0)
    sites = {}
    for role, st in result["stats"].items():
        lp = st["loop"]
        sites[role] = {
            "steps": lp["steps"], "overruns": lp["overruns"],
            "overrun_rate": lp["overruns"] / max(1, lp["steps"]),
            "period_error_us": lp["period_error_us"],
            "missed_remote_samples": lp["missed_remote_samples"],
            "delay_total_ms": st["delay_ms"]["total"],
        }
    return {"duration_s": duration_s, "sites": sites, "channel_energy_min_j": result["audit"]["channel_energy_min_j"]}


def _watchdog(out: Path, cuts: int) -> dict:
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", rerun="off", watchdog_ms=WATCHDOG_MS)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    try:
        if not launch.wait_connected([master, slave], 30.0):
            raise RuntimeError("sites did not connect:\n" + master.log_text() + slave.log_text())
        for _ in range(cuts):
            time.sleep(0.7)
            os.kill(slave.proc.pid, signal.SIGSTOP)
            time.sleep(0.3)
            os.kill(slave.proc.pid, signal.SIGCONT)
        time.sleep(0.5)
    finally:
        os.kill(slave.proc.pid, signal.SIGCONT)
        master.stop()
        slave.stop()
        master.wait(20)
        slave.wait(20)
    st = json.loads((out / "master" / "stats.json").read_text())
    z = np.load(out / "master" / "records.npz")
    cols = {str(c): i for i, c in enumerate(z["columns"])}
    d = z["data"]
    t = d[:, cols["t_ns"]]
    fresh = d[:, cols["fresh_samples"]] > 0
    ramp_ms = 20.0
    reaction, zero_after = [], []
    for e in st["safety"]["events"]:
        if e["kind"] != "watchdog_trip":
            continue
        last = t[fresh & (t < e["t_ns"])].max()
        reaction.append((e["t_ns"] - last) * 1e-6)
        after = t >= e["t_ns"]
        f = np.abs(d[after, cols["f_mc_n[0]"]]) + np.abs(d[after, cols["f_mc_n[1]"]])
        idx = np.nonzero(f == 0.0)[0]
        zero_after.append((t[after][idx[0]] - last) * 1e-6 if idx.size else float("nan"))
    r = np.array(reaction)
    z_ = np.array(zero_after)
    return {
        "cuts": cuts, "trips": len(reaction), "watchdog_ms": WATCHDOG_MS, "ramp_ms": ramp_ms,
        "reaction_ms": {"p50": float(np.median(r)) if r.size else None, "max": float(r.max()) if r.size else None,
                        "all": [round(x, 3) for x in r.tolist()]},
        "reaction_beyond_watchdog_ms_max": float(r.max() - WATCHDOG_MS) if r.size else None,
        # extra trips beyond the cuts happen when the loaded machine stalls a site > watchdog
        "target_met": bool(r.size >= cuts and r.max() <= WATCHDOG_MS + 2.0),
        "remote_force_zero_after_ms": {"p50": float(np.nanmedian(z_)) if z_.size else None,
                                       "max": float(np.nanmax(z_)) if z_.size else None},
    }


def run(quick: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="hb-bench-") as tmp:
        tmp = Path(tmp)
        timing = _loop_timing(tmp / "timing", 5.0 if quick else 60.0)
        wd = _watchdog(tmp / "watchdog", 3 if quick else 10)
    for role, s in timing["sites"].items():
        pe = s["period_error_us"]
        print(f"   {role:6s}: period error p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us, max {pe['max']:.0f} us; "
              f"overruns {s['overruns']} / {s['steps']} ({100 * s['overrun_rate']:.2f} %)")
    print(f"   watchdog {WATCHDOG_MS:g} ms: reaction p50 {wd['reaction_ms']['p50']:.2f} ms, max {wd['reaction_ms']['max']:.2f} ms "
          f"({wd['trips']}/{wd['cuts']} cuts; target <= watchdog + 2 ms: {'met' if wd['target_met'] else 'NOT met'})")
    return {"loop": timing, "watchdog": wd, "load_average": os.getloadavg()}
