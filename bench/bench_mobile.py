"""Real-time factor of chapter 6 scenario 1 (three mobile manipulators + object, 1 kHz).

``python -m bench.run mobile`` (``--quick`` for a 2 s run). The run is the
shipped ``scenarios/ch6_scenario1.toml`` without figures or recording; the
per-step wall time is split into model evaluation (Jacobians, regressor,
inertia estimate: Pinocchio calls), the control law (numpy arithmetic of
chapter 6) and the simulator step (constrained dynamics and constraint
solve). Target: real-time factor >= 5 on the 2-core machine.

The machine is shared: the result records the 1-minute load average at the
start and the process CPU time per step (``cpu_per_step_us``), which is less
sensitive to other jobs than the wall time; compare runs side by side.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from hapbridge.offline import mobile as sim_mobile
from hapbridge.validate import load_toml

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "ch6_scenario1.toml"


def run(quick: bool) -> dict:
    data = load_toml(SCENARIO)
    duration = 2.0 if quick else 20.0
    sc = sim_mobile.parse_scenario(data, {"duration_s": duration})
    load = os.getloadavg()[0]
    cpu0 = time.process_time()
    res = sim_mobile.simulate(sc, progress=False)
    cpu_s = time.process_time() - cpu0
    steps = max(res.steps, 1)
    cost_us = {k[:-2] + "_us": 1e6 * v / steps for k, v in res.cost_s.items()}
    accounted = sum(cost_us.values())
    total_us = 1e6 * res.wall_s / steps
    s = sim_mobile.summarize(sc, res)
    return {
        "scenario": SCENARIO.name,
        "robots": sc.n_robots,
        "rate_hz": 1.0 / sc.dt_s,
        "sim_time_s": res.steps * sc.dt_s,
        "wall_s": res.wall_s,
        "realtime_factor": res.steps * sc.dt_s / res.wall_s,
        "target_realtime_factor": 5.0,
        "per_step_us": {**cost_us, "loop_overhead_us": total_us - accounted, "total_us": total_us},
        "cpu_per_step_us": 1e6 * cpu_s / steps,
        "load_average_1min_at_start": load,
        "check_ee_error_final_m": s["ee_error_final_m"],
        "check_nonfinite_values": s["nonfinite_values"],
    }
