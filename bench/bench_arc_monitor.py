"""What live rerun costs an ARC pair: the monitor thread's drains and the loops' lateness.

Two ARC sites (configs/arc_*.toml: the master-arm double, the simulated mobile
team) as two OS processes over TCP with 500 ms emulated delay each way, run
with ``[monitor] rerun = "off"`` and ``"save"`` in turn (interleaved rounds,
so a slow phase of the shared machine hits both modes alike). Per site and
mode:

- the loop's period error p50 / p99 / max (stats.json), the median over the
  rounds and every round's value;
- the monitor thread's drains (timing.npz): the time it spent per second of
  run, and per drain that took a record chunk (the ``steps / 500`` longest
  drains; the others only find nothing to do) the median and the maximum.

Run: ``python -m bench.run arc_monitor`` (``--quick``: 2 rounds of 4 s).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from hapbridge.bridge import launch
from hapbridge.bridge.runtime.recorder import CHUNK_STEPS

MODES = ("off", "save")


def _one_run(out: Path, rerun: str, duration_s: float) -> dict:
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", delay_ms=500, channel="arc", rerun=rerun,
                                       watchdog_ms=1000.0)
    sites = {role: launch.SiteProcess(cfg, out / role, launch.control_socket_of(cfg))
             for role, cfg in (("master", m_cfg), ("slave", s_cfg))}
    try:
        if not launch.wait_connected(list(sites.values()), 60.0):
            raise RuntimeError("the ARC sites did not connect:\n" + "\n".join(s.log_text() for s in sites.values()))
        time.sleep(duration_s)
    finally:
        for s in sites.values():
            s.stop()
        codes = {role: s.wait(30.0) for role, s in sites.items()}
    if any(codes.values()):
        raise RuntimeError(f"a site failed {codes}:\n" + "\n".join(s.log_text() for s in sites.values()))
    result = {}
    for role in sites:
        st = json.loads((out / role / "stats.json").read_text())
        lp = st["loop"]
        drains = np.load(out / role / "timing.npz")["monitor_drains_ns"]
        ms = np.sort((drains[:, 1] - drains[:, 0]) * 1e-6)[::-1] if drains.size else np.zeros(0)
        with_chunk = ms[:max(1, lp["steps"] // CHUNK_STEPS)] if ms.size else ms
        result[role] = {"steps": lp["steps"], "period_error_us": lp["period_error_us"], "overruns": lp["overruns"],
                        "drain_ms_per_s": float(ms.sum() / st["duration_s"]) if ms.size else 0.0,
                        "chunk_drain_ms_p50": float(np.median(with_chunk)) if with_chunk.size else None,
                        "chunk_drain_ms_max": float(with_chunk.max()) if with_chunk.size else None}
    return result


def _median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def run(quick: bool) -> dict:
    rounds, duration_s = (2, 4.0) if quick else (4, 12.0)
    runs: dict = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory(prefix="hb-bench-arcmon-") as tmp:
        for k in range(rounds):
            for mode in (MODES if k % 2 == 0 else MODES[::-1]):
                runs[mode].append(_one_run(Path(tmp) / f"{mode}{k}", mode, duration_s))
    summary: dict = {}
    for mode, rs in runs.items():
        for role in ("master", "slave"):
            per = [r[role] for r in rs]
            summary.setdefault(role, {})[mode] = {
                "period_error_us_p99_median": _median([p["period_error_us"]["p99"] for p in per]),
                "period_error_us_p99_runs": [p["period_error_us"]["p99"] for p in per],
                "period_error_us_p50_median": _median([p["period_error_us"]["p50"] for p in per]),
                "period_error_us_max_runs": [p["period_error_us"]["max"] for p in per],
                "overruns_runs": [p["overruns"] for p in per],
                "drain_ms_per_s_median": _median([p["drain_ms_per_s"] for p in per]),
                "chunk_drain_ms_p50_median": _median([p["chunk_drain_ms_p50"] for p in per]),
                "chunk_drain_ms_max_runs": [p["chunk_drain_ms_max"] for p in per],
            }
    return {"rounds": rounds, "duration_s": duration_s, "delay_ms_each_way": 500, "link": "tcp", "sites": summary}
