"""The ARC channel across the bridge: does the slave site hold 1 kHz with three mobile manipulators?

``python -m bench.run arc-loop`` (``--quick``: 5 s runs, one round). Two measurements,
each for this tree and for :data:`BASELINE` (the tree before the speed work,
exported with ``git archive`` and put first on ``PYTHONPATH``), the two trees
alternating round by round so that both see the same machine load:

1. Loop timing over the real link: the master site (``configs/arc_master.toml``,
   the master-arm double) and the slave site (``configs/arc_slave.toml``: three
   simulated mobile manipulators stepped in-process each period) as two OS
   processes (:mod:`hapbridge.bridge.launch`, zenoh on loopback, rerun saving
   to a file as shipped), 60 s (quick: 5 s), with a bare deadline loop (the
   daemon's wait and scheduling, a step that does nothing) in a third process
   beside them, as in ``bench loop``: what the machine itself did to any 1 kHz
   loop meanwhile. From each site's ``stats.json``: period error p50 / p99 /
   max (lateness of each step's start against its absolute deadline) and the
   overruns; from ``records.arrow`` and ``timing.npz`` the late steps
   (>= 300 us, the target, and >= 1 ms) and whether they came with a monitor
   drain (against the share of all steps that start in one: what chance would
   give), a garbage collection or a late step of the bare loop.
2. The cost split of the slave step, in-process: the same ``Site.step`` on a
   fake clock (no threads, no sockets), instrumented by the bench
   (:mod:`bench.arc_step_split`), not by timers in the loop code: physics
   (model / solve / integrate / outputs), plant read, the slave laws (sense:
   kinematics and object state; estimator; object law + distribution; bases;
   torques), link receive / send, recording, and the rest of the site step.

Targets (on this 2-core machine): slave period
error p99 <= 300 us and overruns <= 0.5 % of the steps. The load average is
saved with every number; the machine is shared, so only numbers of one run
are compared with each other. Nothing here is asserted in the test suite.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.baseline import export_tree
from bench.bench_loop import _bare_loop, _bare_result, _overlaps
from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch

REPO = Path(__file__).resolve().parent.parent
BASELINE = os.environ.get("HAPBRIDGE_BENCH_BASELINE", "0e64171")
"""The tree compared with this one: the ARC channel as it landed, before the speed work
(``HAPBRIDGE_BENCH_BASELINE=<commit>`` compares with another)."""
TARGET_P99_US = 300.0
TARGET_OVERRUN_RATE = 0.005
LATE_US = (300.0, 1000.0)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _export_baseline(tmp: Path) -> Path:
    """``BASELINE`` as an importable ``hapbridge`` package folder (nothing checked out in the repo)."""
    return export_tree(BASELINE, tmp)


def _late_causes(folder: Path, bare_late_ns: np.ndarray, threshold_us: float) -> dict:
    d, cols, _ = load_records(folder)
    late_us = d[:, cols["late_us"]]
    late = late_us >= threshold_us
    t_late = d[late, cols["t_ns"]].astype(np.int64)
    tm = np.load(folder / "timing.npz")
    monitor = _overlaps(t_late, tm["monitor_drains_ns"])
    gc_hit = _overlaps(t_late, tm["gc_ns"][:, :2])
    bare = np.zeros(t_late.shape, dtype=bool)
    if bare_late_ns.size and t_late.size:
        # the bare loop (late by >= 1 ms) within +-2 ms of this step: the machine stalled everyone
        j = np.clip(np.searchsorted(bare_late_ns, t_late), 1, bare_late_ns.size) - 1
        near = np.minimum(np.abs(bare_late_ns[j] - t_late),
                          np.abs(bare_late_ns[np.minimum(j + 1, bare_late_ns.size - 1)] - t_late))
        bare = near <= 2_000_000
    idx = np.flatnonzero(late)
    episodes = int(1 + np.count_nonzero(np.diff(idx) > 1)) if idx.size else 0
    # the share of all steps that start in a drain window: what "with_monitor_drain" would be by chance
    in_drain = _overlaps(d[:, cols["t_ns"]].astype(np.int64), tm["monitor_drains_ns"])
    return {"threshold_us": threshold_us, "late_steps": int(idx.size), "episodes": episodes,
            "with_monitor_drain": int(monitor.sum()), "steps_in_drain_windows_share": float(in_drain.mean()),
            "with_gc": int(gc_hit.sum()),
            "with_bare_loop_late": int(bare.sum()), "unexplained": int((~(monitor | gc_hit | bare)).sum())}


def _two_sites(out: Path, duration_s: float, env: dict | None, *, rerun: str = "save",
               overrides: dict | None = None) -> dict:
    """One run of the two daemons (and the bare loop beside them); their numbers.

    ``rerun`` and ``overrides`` (``{"master": {...}, "slave": {...}}``) are passed to
    :func:`hapbridge.bridge.launch.site_configs`, for experiments beside the shipped setup."""
    load0 = _load()
    m_cfg, s_cfg = launch.site_configs(out, channel="arc", rerun=rerun, overrides=overrides)
    bare = _bare_loop(duration_s + 15.0)  # covers the sites' start-up and stop too
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg), env=env)
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg), env=env)
    sites = [master, slave]
    try:
        if not launch.wait_connected(sites, 60.0):
            raise RuntimeError("the ARC sites did not connect:\n" + master.log_text() + slave.log_text())
        time.sleep(duration_s)
    finally:
        for s in sites:
            s.stop()
        codes = [s.wait(30.0) for s in sites]
    beside = _bare_result(bare)
    if codes != [0, 0]:
        raise RuntimeError(f"a site exited with {codes}:\n" + master.log_text() + slave.log_text())
    bare_late = np.array(sorted(beside["late_starts_ns"]), dtype=np.int64)
    res = {"load_average_start": load0, "load_average_end": _load(),
           "bare_loop_beside": {"period_error_us": beside["loop"]["period_error_us"],
                                "overruns": beside["loop"]["overruns"], "steps": beside["loop"]["steps"]}}
    for role in ("master", "slave"):
        st = json.loads((out / role / "stats.json").read_text())
        lp = st["loop"]
        res[role] = {"steps": lp["steps"], "overruns": lp["overruns"],
                     "overrun_rate": lp["overruns"] / max(1, lp["steps"]),
                     "period_error_us": lp["period_error_us"], "realtime": lp["realtime"],
                     "records_dropped": lp["records_dropped"], "gc": lp["gc"],
                     "monitor_drain_ms": lp["monitor_drain_ms"],
                     "watchdog_trips": st["safety"]["watchdog_trips"],
                     "late_steps": ([_late_causes(out / role, bare_late, t) for t in LATE_US]
                                    if (out / role / "records.arrow").exists() else None)}
    return res


def _split(steps: int, blocks: int, pythonpath: str | None) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    load0 = _load()
    out = subprocess.run([sys.executable, str(REPO / "bench" / "arc_step_split.py"), str(steps), str(blocks)],
                         capture_output=True, text=True, env=env, cwd="/", timeout=900)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip()[-500:] or f"exit {out.returncode}")
    return {"load_average_start": load0, "load_average_end": _load(), **json.loads(out.stdout)}


def _median_over(rounds: list[dict], path: tuple) -> float:
    vals = []
    for r in rounds:
        v = r
        for k in path:
            v = v[k]
        vals.append(v)
    return float(np.median(vals))


def _print_loop(name: str, r: dict) -> None:
    for role in ("master", "slave"):
        s = r[role]
        pe = s["period_error_us"]
        c3 = s["late_steps"][0] if s["late_steps"] else None
        causes = (f">= 300 us: {c3['late_steps']} steps in {c3['episodes']} episodes (bare loop late too "
                  f"{c3['with_bare_loop_late']}, in a monitor drain {c3['with_monitor_drain']} -- all steps: "
                  f"{100 * c3['steps_in_drain_windows_share']:.1f} % --, gc {c3['with_gc']})"
                  if c3 else "no records")
        print(f"   {name:9s} {role:6s}: period error p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us, max "
              f"{pe['max']:.0f} us; overruns {s['overruns']} / {s['steps']} ({100 * s['overrun_rate']:.2f} %); "
              f"{causes}", flush=True)
    b = r["bare_loop_beside"]["period_error_us"]
    print(f"   {name:9s} bare loop beside: p99 {b['p99']:.1f} us, max {b['max']:.0f} us, overruns "
          f"{r['bare_loop_beside']['overruns']}; load {r['load_average_start']} -> {r['load_average_end']}", flush=True)


def _print_split(name: str, s: dict) -> None:
    st = s["stages_us"]
    laws = " + ".join(f"{k} {st[k]['p50']:.1f}" for k in ("sense", "estimate", "object_wrench", "bases", "torques"))
    ph = s["physics_parts_us"]
    print(f"   {name:9s} slave step p50 {s['slave_step_plain_us']['p50']:.1f} us, p99 "
          f"{s['slave_step_plain_us']['p99']:.1f} us (master {s['master_step_plain_us']['p50']:.1f} us); p50 split: "
          f"physics {st['physics']['p50']:.1f} (model {ph['model']['p50']:.1f}, solve {ph['solve']['p50']:.1f}, "
          f"integrate {ph['integrate']['p50']:.1f}, outputs {ph['outputs']['p50']:.1f}), plant read "
          f"{st['plant_read']['p50']:.1f}, laws {s['laws_total_us']['p50']:.1f} ({laws}), link receive "
          f"{st['link_receive']['p50']:.1f} / send {st['link_send']['p50']:.1f}, record {st['record']['p50']:.1f}, "
          f"rest {st['site_rest']['p50']:.1f}; load {s['load_average_start']}", flush=True)


def run(quick: bool) -> dict:
    duration = 5.0 if quick else 60.0
    rounds = 1 if quick else 2
    steps, blocks = (3000, 3) if quick else (20000, 10)
    loop = {"baseline": [], "this_tree": []}
    split = {"baseline": [], "this_tree": []}
    with tempfile.TemporaryDirectory(prefix="hb-bench-arc-loop-") as tmp:
        tmp = Path(tmp)
        pkgs = str(_export_baseline(tmp))
        trees = (("baseline", pkgs), ("this_tree", None))
        for r in range(rounds):
            for name, pp in trees:
                s = _split(steps, blocks, pp)
                split[name].append(s)
                _print_split(name, s)
        for r in range(rounds):
            for name, pp in trees:
                env = {"PYTHONPATH": pp} if pp else None
                res = _two_sites(tmp / f"{name}{r}", duration, env)
                loop[name].append(res)
                _print_loop(name, res)
    summary = {}
    for name in loop:
        summary[name] = {
            role: {"period_error_p99_us": _median_over(loop[name], (role, "period_error_us", "p99")),
                   "period_error_p50_us": _median_over(loop[name], (role, "period_error_us", "p50")),
                   "period_error_max_us": _median_over(loop[name], (role, "period_error_us", "max")),
                   "overrun_rate": _median_over(loop[name], (role, "overrun_rate"))}
            for role in ("master", "slave")}
        summary[name]["slave_step_p50_us"] = _median_over(split[name], ("slave_step_plain_us", "p50"))
        summary[name]["slave_step_p99_us"] = _median_over(split[name], ("slave_step_plain_us", "p99"))
    s = summary["this_tree"]["slave"]
    met = s["period_error_p99_us"] <= TARGET_P99_US and s["overrun_rate"] <= TARGET_OVERRUN_RATE
    b = summary["baseline"]
    t = summary["this_tree"]
    print(f"   medians over {rounds} round(s): slave period error p99 baseline {b['slave']['period_error_p99_us']:.0f} us"
          f" -> this tree {t['slave']['period_error_p99_us']:.0f} us; overruns {100 * b['slave']['overrun_rate']:.2f} %"
          f" -> {100 * t['slave']['overrun_rate']:.2f} %; slave step p50 {b['slave_step_p50_us']:.0f} -> "
          f"{t['slave_step_p50_us']:.0f} us, p99 {b['slave_step_p99_us']:.0f} -> {t['slave_step_p99_us']:.0f} us")
    print(f"   target slave p99 <= {TARGET_P99_US:g} us and overruns <= {100 * TARGET_OVERRUN_RATE:g} %: "
          f"{'met' if met else 'NOT met'}")
    return {"baseline_commit": BASELINE, "duration_s": duration, "rounds": rounds, "link": "zenoh",
            "cost_split_source": "in-process Site.step on a fake clock, instrumented by bench/arc_step_split.py",
            "summary": summary, "target_met": met, "loop_rounds": loop, "split_rounds": split,
            "load_average_end": _load()}
