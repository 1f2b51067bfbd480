"""Cost of one 1 ms step of the mobile-manipulator simulator.

For 1, 2 and 3 robots holding one object (and 3 robots without it) the step
is split into model evaluation (M and bias from Pinocchio; end-effector
positions, Jacobians and J_dot nu as closed forms),
constraint solve (reduced terms + KKT), integration and outputs; the real-time
factor of the simulator alone is ``dt / (wall time per step)``. Also reports
the grasp drift of the default drift correction against classical Baumgarte
for a falling held object (accuracy, not speed).

Run: ``.venv/bin/python -m bench.run mobile_sim`` (``--quick`` for a smoke run).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from hapbridge.models.mobile import MobileManipulatorModel, MobileManipulatorParams
from hapbridge.sim_devices.mobile import MobileSim, ObjectSetup, RobotSetup

P = MobileManipulatorParams.table_6_1()
Q0 = [[-1.2, 0.0, 0.0, 0.0, 0.2], [1.0, 1.2, math.pi, 0.3, 0.1], [1.0, -1.2, math.pi / 2, 0.5, 0.3]]
ETA0 = [[0.3, 0.1, 0.2, -0.1], [0.1, -0.2, 0.1, 0.2], [0.2, 0.1, -0.2, 0.0]]


def _team(n: int, with_object: bool, **kw) -> MobileSim:
    robots = [RobotSetup(P, Q0[i], ETA0[i]) for i in range(n)]
    obj = None
    if with_object:
        model = MobileManipulatorModel(P)
        c = np.mean([model.ee_position(q) for q in Q0[:n]], axis=0)
        obj = ObjectSetup(20.0, 4.0, [c[0], c[1], c[2], 0.0])
    return MobileSim(robots, obj, **kw)


def _torques(steps: int, n: int) -> np.ndarray:
    t = np.arange(steps)[:, None] * 1e-3
    i = np.arange(n)[None, :]
    out = np.empty((steps, n, 4))
    out[..., 0] = 8 * np.sin(1.3 * t + i)
    out[..., 1] = 6 * np.cos(0.9 * t + 2 * i)
    out[..., 2] = 3 * np.sin(2.1 * t + i)
    out[..., 3] = 40 + 10 * np.sin(1.7 * t) + 0 * i
    return out


def _time_case(n: int, with_object: bool, steps: int) -> dict:
    sim = _team(n, with_object)
    tau = _torques(steps, n)
    for k in range(50):                       # warm-up
        sim.step(tau[k])
    sim = _team(n, with_object)
    lat = np.empty(steps)
    drift = 0.0
    t0 = time.perf_counter_ns()
    c0 = time.thread_time_ns()
    for k in range(steps):
        a = time.perf_counter_ns()
        out = sim.step(tau[k])
        lat[k] = time.perf_counter_ns() - a
        if with_object:
            drift = max(drift, out.grasp_drift_max_m)
    wall_ns = time.perf_counter_ns() - t0
    cpu_ns = time.thread_time_ns() - c0
    per_step_us = lat.mean() / 1e3
    split = {f"{k}_us": v / steps / 1e3 for k, v in sim.timing_ns.items()}
    split["other_us"] = per_step_us - sum(split.values())
    return {
        "robots": n, "object": with_object, "steps": steps,
        "per_step_us_mean": round(per_step_us, 2),
        "cpu_per_step_us": round(cpu_ns / steps / 1e3, 2),
        "per_step_us_p50": round(float(np.percentile(lat, 50)) / 1e3, 2),
        "per_step_us_p99": round(float(np.percentile(lat, 99)) / 1e3, 2),
        "split_us": {k: round(v, 2) for k, v in split.items()},
        "real_time_factor": round(sim.dt_s * steps / (wall_ns * 1e-9), 2),
        "grasp_drift_max_m": drift,
    }


def _drift_case(steps: int) -> dict:
    """Passive fall of the held object (no torques): drift and energy error."""
    res = {}
    for name, kw in (("discrete_beta_0.3", {}), ("baumgarte_w_50", {"baumgarte_omega_rps": 50.0})):
        sim = _team(3, True, **kw)
        e0 = sum(sim.energy())
        drift = de = 0.0
        for _ in range(steps):
            out = sim.step(np.zeros((3, 4)))
            drift = max(drift, out.grasp_drift_max_m)
            de = max(de, abs(sum(sim.energy()) - e0))
        res[name] = {"grasp_drift_max_m": drift, "energy_error_max_j": de}
    return res


def run(quick: bool) -> dict:
    load = os.getloadavg()[0]
    steps = 300 if quick else 5000
    cases = [_time_case(n, True, steps) for n in (1, 2, 3)] + [_time_case(3, False, steps)]
    three = cases[2]
    return {
        "load_average_1min_at_start": load,
        "note": "2 shared cores: p50 and cpu_per_step are the robust numbers when the load average is above 1",
        "dt_s": 1e-3,
        "cases": cases,
        "three_robots_object_real_time_factor": three["real_time_factor"],
        "three_robots_object_per_step_us": three["per_step_us_mean"],
        "drift_correction_falling_object_2s": _drift_case(300 if quick else 2000),
    }
