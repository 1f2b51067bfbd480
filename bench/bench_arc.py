"""Chapter-7 ARC at 1 kHz: real-time factor of the offline run and the slave-side step cost.

``python -m bench.run arc`` (``--quick`` for 2 s runs). Three measurements:

1. The offline run of the shipped ``scenarios/ch7_smms.toml`` (one master,
   three mobile manipulators + object, estimator; no figures or recording):
   real-time factor and wall time per step split into the master site's step,
   the slave site's (laws, plant, receiver, records) and, within it, the
   physics (the constrained simulator step) -- and the loop overhead (the
   in-process wires, the end checks). Target: real-time factor >= 5.
2. The slave-side step as the ARC slave site runs it, per period:
   :meth:`SlaveTeamARC.step` alone and with the physics step, over
   ``steps`` consecutive periods; p50 / p99 / max. The site needs it well
   under 1 ms.
3. The chapter-6 loop (``scenarios/ch6_scenario1.toml``) in the same process,
   as the reference for the machine's state: the machine is shared, and its
   speed changes by 2x from hour to hour (docs/arc.md compares the two).

Speed is printed and saved, never asserted in tests.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from hapbridge.offline import arc, mobile
from hapbridge.validate import load_toml

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "ch7_smms.toml"
CH6 = ROOT / "scenarios" / "ch6_scenario1.toml"


def _offline(duration_s: float) -> dict:
    sc = arc.parse_scenario(load_toml(SCENARIO), {"duration_s": duration_s}, base_dir=SCENARIO.parent)
    cpu0 = time.process_time()
    res = arc.simulate(sc, progress=False)
    cpu = time.process_time() - cpu0
    steps = max(res.steps, 1)
    phases = {f"{k}_us": v / 1e3 / steps for k, v in res.cost_ns.items()}
    total = 1e6 * res.wall_s / steps
    s = arc.summarize(sc, res)
    return {
        "sim_time_s": res.steps * sc.dt_s,
        "wall_s": res.wall_s,
        "realtime_factor": res.steps * sc.dt_s / res.wall_s,
        "target_realtime_factor": 5.0,
        "per_step_us": {**phases, "loop_overhead_us": total - sum(phases.values()), "total_us": total},
        "cpu_per_step_us": 1e6 * cpu / steps,
        "check_failure": s["failure"],
        "check_theta_e_error_final": s["theta_e_error_final"],
    }


def _slave_steps(steps: int) -> dict:
    """The slave site alone, period by period (laws, then laws + physics), after a 0.5 s warm-up."""
    sc = arc.parse_scenario(load_toml(SCENARIO), {"duration_s": 1.0}, base_dir=SCENARIO.parent)
    half = arc.Lockstep.from_configs(*arc.site_configs(sc)).slave.half      # the slave site's half, alone
    plant, team = half.plant, half.laws
    ns = time.perf_counter_ns
    laws, both = [], []
    for k in range(500 + steps):
        x_m = [0.002 * np.sin(np.pi * k * 1e-3), 0.01 * np.sin(np.pi * k * 1e-3)]
        t0 = ns()
        rd = plant.read()
        plant.command(team.step(rd.q, rd.eta, rd.f_e_n, x_m))
        t1 = ns()
        plant.advance()
        t2 = ns()
        if k >= 500:
            laws.append(t1 - t0)
            both.append(t2 - t0)

    def stats(v):
        a = np.array(v) / 1e3
        return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max()),
                "mean_us": float(a.mean())}

    return {"periods": steps, "slave_laws": stats(laws), "slave_laws_and_physics": stats(both)}


def _ch6(duration_s: float) -> dict:
    sc = mobile.parse_scenario(load_toml(CH6), {"duration_s": duration_s})
    cpu0 = time.process_time()
    res = mobile.simulate(sc, progress=False)
    cpu = time.process_time() - cpu0
    steps = max(res.steps, 1)
    return {"realtime_factor": res.steps * sc.dt_s / res.wall_s, "total_us": 1e6 * res.wall_s / steps,
            "cpu_per_step_us": 1e6 * cpu / steps}


def run(quick: bool) -> dict:
    duration = 2.0 if quick else 20.0
    load = os.getloadavg()[0]
    offline = _offline(duration)
    slave = _slave_steps(1000 if quick else 5000)
    ch6 = _ch6(duration)
    return {
        "scenario": SCENARIO.name,
        "rate_hz": 1000.0,
        "load_average_1min_at_start": load,
        "load_average_1min_at_end": os.getloadavg()[0],
        "offline": offline,
        "slave_step": slave,
        "ch6_reference_same_process": ch6,
        "ch7_cpu_over_ch6_cpu": offline["cpu_per_step_us"] / ch6["cpu_per_step_us"],
    }
