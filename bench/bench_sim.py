"""``hapbridge sim`` speed and the site step, this tree and a baseline side by side.

Three measurements, each for :data:`BASELINE` (exported with ``git archive``, imported
in a process of its own) and for this tree, alternating round by round so both see the
same machine load:

- ``hapbridge sim scenarios/table3_4_case2.toml`` (chapter 3: 2 masters, 3 slaves, a wall,
  varying delays): the real-time factor of the simulation loop alone
  (``realtime_factor`` of ``summary.json``);
- ``hapbridge sim scenarios/ch7_smms.toml`` (chapter 7: the master arm and three mobile
  manipulators): the same;
- the site step of a 2-port TDPC master site on a fake clock without the double's physics
  (:mod:`bench.bench_site`'s measurement).

Each sim runs with ``--no-figures --no-rrd`` in a fresh process. Targets (this machine,
the tree before the channel halves): table 3.4 case 2 ~90x real time, ch7_smms ~2.5x,
the site step at or below the baseline's p50.

Run: ``python -m bench.run sim`` (``--quick``: shorter runs, one round);
``HAPBRIDGE_BENCH_BASELINE=<commit>`` compares with another tree.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.baseline import export_tree
from bench.bench_site import _run_one as site_step

BASELINE = os.environ.get("HAPBRIDGE_BENCH_BASELINE", "579b42b")
"""main before the channel halves (the pairing of protocol version 4 included)."""
SCENARIOS = {"table3_4_case2": 20.0, "ch7_smms": 30.0}
"""Scenario -> its full duration (s)."""


def _sim(pythonpath: str | None, name: str, duration_s: float, out: Path) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    code = ("import sys; from hapbridge import cli; "
            "sys.exit(cli.main(['sim', sys.argv[1], '--out', sys.argv[2], '--duration', sys.argv[3], "
            "'--no-figures', '--no-rrd']))")
    res = subprocess.run([sys.executable, "-c", code, f"{name}.toml", str(out), str(duration_s)],
                         capture_output=True, text=True, env=env, cwd="/", timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"{name}: exit {res.returncode}: {res.stderr.strip()[-400:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"realtime_factor": s["realtime_factor"], "wall_time_s": s["wall_time_s"],
            "us_per_step": 1e6 * s["wall_time_s"] / round(s["duration_s"] / (s.get("dt_s") or s["control_dt_s"]))}


def run(quick: bool) -> dict:
    rounds = 1 if quick else 3
    steps = 3000 if quick else 20000
    load0 = os.getloadavg()
    raw: dict = {name: {"baseline": [], "this_tree": []} for name in (*SCENARIOS, "site_step")}
    with tempfile.TemporaryDirectory(prefix="hb-bench-sim-") as tmp:
        tmp = Path(tmp)
        trees = (("baseline", str(export_tree(BASELINE, tmp))), ("this_tree", None))
        for r in range(rounds):
            for tree, pp in trees:
                for name, duration in SCENARIOS.items():
                    d = min(duration, 5.0 if name == "table3_4_case2" else 4.0) if quick else duration
                    raw[name][tree].append(_sim(pp, name, d, tmp / f"{tree}-{name}-{r}"))
                raw["site_step"][tree].append(site_step(pp, steps))
    summary: dict = {}
    for name in SCENARIOS:
        summary[name] = {tree: {k: float(np.median([x[k] for x in runs])) for k in runs[0]}
                         for tree, runs in raw[name].items()}
        b, t = summary[name]["baseline"], summary[name]["this_tree"]
        print(f"   {name:15s}: real-time factor {b['realtime_factor']:7.2f}x (baseline) -> "
              f"{t['realtime_factor']:7.2f}x (this tree); {b['us_per_step']:7.1f} -> {t['us_per_step']:7.1f} us/step")
    summary["site_step"] = {tree: {k: {q: float(np.median([x[k][q] for x in runs])) for q in runs[0][k]}
                                   for k in runs[0]} for tree, runs in raw["site_step"].items()}
    b, t = (summary["site_step"][x]["step_without_physics_us"] for x in ("baseline", "this_tree"))
    print(f"   site step (2-port TDPC master, without the double's physics): p50 {b['p50']:.1f} -> {t['p50']:.1f} us, "
          f"p99 {b['p99']:.1f} -> {t['p99']:.1f} us")
    return {"baseline_commit": BASELINE, "rounds": rounds, "site_steps_per_round": steps, "summary": summary,
            "raw": raw, "load_average_start": load0, "load_average_end": os.getloadavg()}
