"""TDPC step cost and the real-time factor of the chapter-3 runner.

- Step cost (µs per control step: weighted channel + every PO + every PC +
  slave PD + energy account) of :class:`hapbridge.control.tdpc.Channel` for
  1x1, 2x2, 2x3, 8x8 and 32x32, scalar-Python and vectorised-numpy paths side
  by side (random but fixed inputs, switching mode, varying-delay observers).
- Real-time factor of ``scenarios/table3_4_case2.toml`` (2 masters, 3 slaves,
  20 s at 1 kHz, 10 plant sub-steps): the simulation loop alone, and the whole
  run with figures and run.rrd.

Targets on the 2-core machine: 2x2 step <= 10 µs; that scenario >= 100x real time.

Run: ``python -m bench.run tdpc`` (``--quick`` for a smoke check).
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from pathlib import Path

import numpy as np

from hapbridge.bridge import sim_tdpc
from hapbridge.bridge.scenario import load_toml
from hapbridge.control import tdpc

SIZES = [(1, 1), (2, 2), (2, 3), (8, 8), (32, 32)]
SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "table3_4_case2.toml"


def _weights(n_rows: int, n_cols: int, rng) -> np.ndarray:
    w = rng.uniform(0.1, 1.0, (n_rows, n_cols))
    return w / np.sqrt(n_cols * (w ** 2).sum(axis=0, keepdims=True))


def step_cost_us(n_m: int, n_s: int, vectorised: bool, steps: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean cost of one :meth:`Channel.step` (µs)."""
    rng = np.random.default_rng(n_m * 100 + n_s)
    ch = tdpc.Channel(_weights(n_s, n_m, rng), _weights(n_m, n_s, rng), 2.5, 2.5, eps=1.0, mode="switching",
                      vectorised=vectorised)
    conv = (lambda a: np.asarray(a)) if vectorised else (lambda a: [float(x) for x in a])
    inputs = [(conv(rng.normal(0, 0.3, n_m)), conv(rng.normal(0, 2, n_s)), conv(rng.normal(0, 0.05, n_s)),
               conv(rng.normal(0, 0.3, n_s)), conv(rng.normal(0, 0.3, n_m))) for _ in range(64)]
    best = float("inf")
    step = ch.step
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(steps):
            vm, fd, xs, vs, vd = inputs[k & 63]
            step(vm, fd, xs, vs, vd, 0.001)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def realtime(duration_s: float, *, outputs: bool, repeats: int = 3) -> dict:
    """Best of ``repeats`` whole runs (``run_scenario``: validate, simulate,
    summarise, write summary.json and, with ``outputs``, figures and run.rrd)."""
    data = load_toml(SCENARIO)
    best = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            with contextlib.redirect_stderr(io.StringIO()):    # the scenario's aggregate-weights warning
                s = sim_tdpc.run_scenario(data, source=SCENARIO, out_dir=tmp,
                                          overrides={"duration_s": duration_s, "figures": outputs, "rrd": outputs})
            total = time.perf_counter() - t0
        if best is None or total < best[0]:
            best = (total, s)
    total, s = best
    return {"duration_s": duration_s, "repeats": repeats, "loop_wall_time_s": s["wall_time_s"],
            "loop_realtime_factor": s["realtime_factor"], "total_wall_time_s": total,
            "total_realtime_factor": duration_s / total, "output_time_s": s["output_time_s"],
            "plant_substep_loops": s["plant_substep_loops"]}


def run(quick: bool) -> dict:
    steps = 2000 if quick else 20000
    costs = {}
    for n_m, n_s in SIZES:
        py = step_cost_us(n_m, n_s, False, steps if n_m * n_s <= 64 else steps // 10)
        np_ = step_cost_us(n_m, n_s, True, steps)
        costs[f"{n_m}x{n_s}"] = {"scalar_us": round(py, 3), "numpy_us": round(np_, 3),
                                 "default_path": "numpy" if n_m * n_s >= tdpc.VECTORISE_FROM_PAIRS else "scalar"}
        print(f"   {n_m}x{n_s}: scalar {py:8.2f} us   numpy {np_:8.2f} us", flush=True)
    duration = 4.0 if quick else 20.0
    rt_bare = realtime(duration, outputs=False)
    print(f"   table3_4_case2 {duration:.0f} s, no outputs: loop {rt_bare['loop_realtime_factor']:.1f}x, "
          f"total {rt_bare['total_realtime_factor']:.1f}x real time", flush=True)
    rt_out = realtime(duration, outputs=True, repeats=1 if quick else 2)
    print(f"   table3_4_case2 {duration:.0f} s, figures + rrd: total {rt_out['total_realtime_factor']:.1f}x real time "
          f"(outputs {rt_out['output_time_s']:.2f} s)", flush=True)
    return {
        "step_cost_us": costs,
        "target_2x2_step_us": 10.0,
        "meets_2x2_target": costs["2x2"]["scalar_us"] <= 10.0,
        "scenario": str(SCENARIO.name),
        "realtime_no_outputs": rt_bare,
        "realtime_with_outputs": rt_out,
        "target_realtime_factor": 100.0,
        "meets_realtime_target": rt_bare["total_realtime_factor"] >= 100.0,
        "meets_realtime_target_loop_only": rt_bare["loop_realtime_factor"] >= 100.0,
    }
