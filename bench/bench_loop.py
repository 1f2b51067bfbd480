"""Loop timing and watchdog reaction of the two-site daemon, with a bare loop as the reference.

1. Reference alone: a bare Python deadline loop (``hapbridge.bridge.runtime.rt_loop.RtLoop``
   with the daemon's wait, spin and scheduling request, and a step that does
   nothing) in its own process, for the run's duration: what this machine and
   Python give any 1 kHz loop.
2. Loop timing: the master and slave sites as two OS processes (point-mass
   doubles + switching TDPC + TCP link + rerun recording), 60 s (quick: 5 s),
   with the bare loop running beside them. Per site: period error p50/p99/max
   (lateness of each step's start against its absolute deadline) and the
   overrun rate. Each late step (> 1 ms) is attributed: did it start during
   (or within 1 ms after) one of the site's monitor drains (batch work under
   the GIL), one of its garbage collections, or a stall the bare loop saw at
   the same time (the machine)? The daemon writes those windows to
   ``timing.npz``.
3. Watchdog reaction: in a second run the slave process is frozen (SIGSTOP)
   for 0.3 s, 10 times (quick: 3); for every cut the master's reaction time
   is the age of its newest remote sample when its watchdog trips (target
   <= watchdog + 2 ms), and the time from that sample's sending until the
   remote force it displays is zero (watchdog + ramp + a period).

Targets (on this 2-core machine, both sites): period error p99 <= 100 us,
max <= 2 ms.

Run: ``python -m bench.run loop`` (``--quick`` for the short version).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch
from hapbridge.bridge.config import FIFO_SPIN_US
from hapbridge.cli import demo

WATCHDOG_MS = 50.0
LATE_US = 1000.0
"""A step this late or later is attributed to a cause."""

_BARE = r'''
import json, sys, time
import numpy as np
from hapbridge.bridge.runtime.rt_loop import RtLoop
from hapbridge.realtime import freeze_gc, setup_thread
duration_s, priority, spin_us = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
res = setup_thread(priority)
starts = []
t_end = [0]
def step(now, late):
    if now >= t_end[0]:
        loop.stop()
loop = RtLoop(1_000_000, step, spin_ns=int(spin_us * 1e3))
freeze_gc()
t_end[0] = time.perf_counter_ns() + int(duration_s * 1e9)
st = loop.run()
n = min(loop.steps, len(loop.lateness_ns))
lat = loop.lateness_ns[:n]
t0 = loop.t0_ns
late_idx = np.nonzero(lat > 1_000_000)[0]
print(json.dumps({"loop": st.as_dict(), "realtime": [r.detail for r in res],
                  "late_starts_ns": [int(t0 + k * 1_000_000 + lat[k]) for k in late_idx],
                  "late_us": [float(lat[k] * 1e-3) for k in late_idx]}))
'''


def _bare_loop(duration_s: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _BARE, str(duration_s), "50", str(FIFO_SPIN_US)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _bare_result(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"bare loop failed: {err.strip()[-300:]}")
    return json.loads(out)


def _overlaps(t: np.ndarray, windows: np.ndarray, margin_ns: int = 1_000_000) -> np.ndarray:
    """For each time in ``t``: does it fall in [start, end + margin] of a window?"""
    if windows.size == 0 or t.size == 0:
        return np.zeros(t.shape, dtype=bool)
    order = np.argsort(windows[:, 0])
    starts, ends = windows[order, 0], windows[order, 1] + margin_ns
    i = np.searchsorted(starts, t, side="right") - 1
    ok = i >= 0
    hit = np.zeros(t.shape, dtype=bool)
    hit[ok] = t[ok] <= ends[i[ok]]
    return hit


def _attribute(folder: Path, bare_late_ns: np.ndarray) -> dict:
    d, cols, _ = load_records(folder)
    late = d[:, cols["late_us"]] >= LATE_US
    t_late = d[late, cols["t_ns"]].astype(np.int64)
    tm = np.load(folder / "timing.npz")
    monitor = _overlaps(t_late, tm["monitor_drains_ns"])
    gc_hit = _overlaps(t_late, tm["gc_ns"][:, :2])
    bare = np.zeros(t_late.shape, dtype=bool)
    if bare_late_ns.size:
        # the bare loop was late within +-2 ms of this step: the machine stalled everyone
        j = np.searchsorted(bare_late_ns, t_late)
        for k, (jj, tt) in enumerate(zip(j, t_late)):
            near = [bare_late_ns[x] for x in (jj - 1, jj) if 0 <= x < bare_late_ns.size]
            bare[k] = any(abs(tt - b) <= 2_000_000 for b in near)
    n = int(t_late.size)
    return {"late_steps": n, "with_monitor_drain": int(monitor.sum()), "with_gc": int(gc_hit.sum()),
            "with_bare_loop_late": int(bare.sum()),
            "unexplained": int((~(monitor | gc_hit | bare)).sum()),
            "late_us_max": float(d[late, cols["late_us"]].max()) if n else None}


def _loop_timing(out: Path, duration_s: float) -> dict:
    alone = _bare_result(_bare_loop(duration_s))
    bare = _bare_loop(duration_s + 8.0)  # covers the sites' start-up too
    result = demo.main(out, duration_s=duration_s, link="tcp", rerun="save", quiet=True, watchdog_ms=1000.0)
    beside = _bare_result(bare)
    bare_late = np.array(sorted(beside["late_starts_ns"]), dtype=np.int64)
    sites = {}
    for role, st in result["stats"].items():
        lp = st["loop"]
        sites[role] = {
            "steps": lp["steps"], "overruns": lp["overruns"],
            "overrun_rate": lp["overruns"] / max(1, lp["steps"]),
            "period_error_us": lp["period_error_us"],
            "missed_remote_samples": lp["missed_remote_samples"],
            "delay_total_ms": st["delay_ms"]["total"],
            "gc": lp.get("gc"), "monitor_drain_ms": lp.get("monitor_drain_ms"),
            "late_step_causes": _attribute(out / role, bare_late),
        }
    return {"duration_s": duration_s, "sites": sites, "channel_energy_min_j": result["audit"]["channel_energy_min_j"],
            "bare_loop_alone": {"period_error_us": alone["loop"]["period_error_us"], "overruns": alone["loop"]["overruns"],
                                "steps": alone["loop"]["steps"], "realtime": alone["realtime"]},
            "bare_loop_beside_sites": {"period_error_us": beside["loop"]["period_error_us"],
                                       "overruns": beside["loop"]["overruns"], "steps": beside["loop"]["steps"]}}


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
    d, cols, _ = load_records(out / "master")
    t = d[:, cols["t_ns"]]
    age = d[:, cols["remote_age_ms"]]
    ramp_ms = 20.0
    reaction, zero_after = [], []
    for e in st["safety"]["events"]:
        if e["kind"] != "watchdog_trip":
            continue
        i = int(np.searchsorted(t, e["t_ns"]))
        last = e["t_ns"] - age[i] * 1e6  # when the newest sample was sent (local clock)
        reaction.append(age[i])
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
    for name in ("bare_loop_alone", "bare_loop_beside_sites"):
        pe = timing[name]["period_error_us"]
        print(f"   {name:22s}: period error p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us, max {pe['max']:.0f} us; "
              f"overruns {timing[name]['overruns']} / {timing[name]['steps']}")
    for role, s in timing["sites"].items():
        pe = s["period_error_us"]
        c = s["late_step_causes"]
        print(f"   {role:22s}: period error p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us, max {pe['max']:.0f} us; "
              f"overruns {s['overruns']} / {s['steps']} ({100 * s['overrun_rate']:.2f} %); late (>= 1 ms) steps "
              f"{c['late_steps']}: monitor drain {c['with_monitor_drain']}, gc {c['with_gc']}, bare loop late too "
              f"{c['with_bare_loop_late']}, unexplained {c['unexplained']}")
    met = all(s["period_error_us"]["p99"] <= 100.0 and s["period_error_us"]["max"] <= 2000.0
              for s in timing["sites"].values())
    print(f"   targets p99 <= 100 us and max <= 2 ms on both sites: {'met' if met else 'NOT met'}")
    print(f"   watchdog {WATCHDOG_MS:g} ms: reaction p50 {wd['reaction_ms']['p50']:.2f} ms, max {wd['reaction_ms']['max']:.2f} ms "
          f"({wd['trips']}/{wd['cuts']} cuts; target <= watchdog + 2 ms: {'met' if wd['target_met'] else 'NOT met'})")
    return {"loop": timing, "watchdog": wd, "timing_targets_met": met, "load_average": os.getloadavg()}
