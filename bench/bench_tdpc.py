"""TDPC step cost and the real-time factor of the chapter-3 runner.

- Law cost (µs per control step: the weighted sums (3.30)/(3.31), every PO,
  every PC, the slave PDs and the local powers) of the two TDPC channel halves'
  port laws (:mod:`hapbridge.bridge.runtime.ports`, without their devices) for
  1x1, 2x2, 2x3, 8x8 and 32x32 (random but fixed inputs, switching mode,
  varying-delay observers).
- Real-time factor (simulated seconds per wall-clock second) of
  ``scenarios/table3_4_case2.toml`` (2 masters, 3 slaves, 20 s at 1 kHz,
  10 plant sub-steps), three figures side by side:

  ``loop``
      the simulation loop alone (the summary's ``realtime_factor``);
  ``whole run, no outputs``
      one :func:`~hapbridge.offline.tdpc.run_scenario` call with
      ``figures = rrd = False``: validation, set-up, loop, post-processing,
      summary and summary.json (what ``hapbridge sim ... --no-figures
      --no-rrd`` costs after start-up);
  ``whole run, figures + rrd``
      the same with the five PNG figures and run.rrd; the first such call in
      a process also pays for importing matplotlib and rerun (reported
      separately as ``first_call``).

  Each is the best of a few repeats in one warm process (the machine is
  shared; best-of removes other users' load). ``cli_process`` adds one fresh
  ``hapbridge sim --no-figures --no-rrd`` process (interpreter start-up and
  imports included) for the user's view.

Targets on the 2-core machine: 2x2 laws <= 10 µs; the whole run without
outputs >= 100x real time (not met since ``hapbridge sim`` runs the two sites'
devices, receivers and records: ``bench.run sim`` compares it with the tree before).

Run: ``python -m bench.run tdpc`` (``--quick`` for a smoke check).
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hapbridge.offline import tdpc as sim_tdpc
from hapbridge.validate import load_toml
from hapbridge.control import tdpc

SIZES = [(1, 1), (2, 2), (2, 3), (8, 8), (32, 32)]
SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "table3_4_case2.toml"


def _weights(n_rows: int, n_cols: int, rng) -> np.ndarray:
    w = rng.uniform(0.1, 1.0, (n_rows, n_cols))
    return w / np.sqrt(n_cols * (w ** 2).sum(axis=0, keepdims=True))


def step_cost_us(n_m: int, n_s: int, steps: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean cost of one period of both halves' port laws (µs)."""
    from hapbridge.bridge.config import ControllerConfig
    from hapbridge.bridge.runtime.ports import TdpcMasterHalf, TdpcSlaveHalf

    rng = np.random.default_rng(n_m * 100 + n_s)
    av, af = _weights(n_s, n_m, rng), _weights(n_m, n_s, rng)

    def ctrl(n_local, n_remote):
        return ControllerConfig(av, af, (2.5,) * n_local, (2.5,) * n_remote, "switching", 1.0,
                                (tdpc.P_N_PER_M,) * n_s, (tdpc.D_NS_PER_M,) * n_s)

    master, slave = TdpcMasterHalf(ctrl(n_m, n_s), [None] * n_m, None), TdpcSlaveHalf(ctrl(n_s, n_m), [None] * n_s, None)
    inputs = [([float(x) for x in rng.normal(0, 0.3, n_m)], [float(x) for x in rng.normal(0, 2, n_s)],
               [float(x) for x in rng.normal(0, 0.05, n_s)], [float(x) for x in rng.normal(0, 0.3, n_s)],
               [float(x) for x in rng.normal(0, 0.3, n_m)]) for _ in range(64)]
    best = float("inf")
    m_law, s_law = master.port_law, slave.port_law
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(steps):
            vm, fd, xs, vs, vd = inputs[k & 63]
            master.power_w = slave.power_w = 0.0
            for i in range(n_m):
                m_law(i, 0.0, vm[i], fd, 1.0, 0.001)
            for j in range(n_s):
                s_law(j, xs[j], vs[j], vd, 1.0, 0.001)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def realtime(duration_s: float, *, outputs: bool, repeats: int = 3) -> dict:
    """Best of ``repeats`` whole runs (``run_scenario``: validate, simulate,
    summarise, write summary.json and, with ``outputs``, figures and run.rrd).

    Returns
    -------
    dict
        ``loop_*`` (the simulation loop), ``total_*`` (the whole call, timed
        here), ``output_time_s`` and the first call's total (which may include
        importing the plotting and recording libraries).
    """
    data = load_toml(SCENARIO)
    best = None
    first_total = None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            with contextlib.redirect_stderr(io.StringIO()):    # the scenario's aggregate-weights warning
                s = sim_tdpc.run_scenario(data, source=SCENARIO, out_dir=tmp,
                                          overrides={"duration_s": duration_s, "figures": outputs, "rrd": outputs})
            total = time.perf_counter() - t0
        if first_total is None:
            first_total = total
        if best is None or total < best[0]:
            best = (total, s)
    total, s = best
    return {"duration_s": duration_s, "repeats": repeats, "loop_wall_time_s": s["wall_time_s"],
            "loop_realtime_factor": s["realtime_factor"], "total_wall_time_s": total,
            "total_realtime_factor": duration_s / total, "overhead_outside_loop_s": total - s["wall_time_s"],
            "output_time_s": s["output_time_s"], "first_call_total_wall_time_s": first_total,
            "first_call_total_realtime_factor": duration_s / first_total,
            "plant_substep_loops": s["plant_substep_loops"]}


def outputs_breakdown(duration_s: float, repeats: int = 2) -> dict:
    """Best-of-``repeats`` time of the figures and of run.rrd alone (warm: the
    libraries are already imported by the whole runs before)."""
    with contextlib.redirect_stderr(io.StringIO()):
        sc = sim_tdpc.load_scenario(load_toml(SCENARIO), source=SCENARIO, overrides={"duration_s": duration_s})
    res = sim_tdpc.simulate(sc)
    fig_s = rrd_s = float("inf")
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            sim_tdpc.write_figures(Path(tmp), sc, res)
            t1 = time.perf_counter()
            sim_tdpc.write_rrd(Path(tmp) / "run.rrd", sc, res)
            t2 = time.perf_counter()
        fig_s, rrd_s = min(fig_s, t1 - t0), min(rrd_s, t2 - t1)
    return {"figures_s": fig_s, "rrd_s": rrd_s, "points_per_line_max": sim_tdpc.PLOT_POINTS}


def cli_process(duration_s: float) -> dict:
    """One fresh ``hapbridge sim --no-figures --no-rrd`` process, start-up and imports included."""
    code = "import sys; from hapbridge import cli; sys.exit(cli.main(sys.argv[1:]))"
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code, "sim", str(SCENARIO), "--out", tmp, "--duration",
                               str(duration_s), "--no-figures", "--no-rrd"], capture_output=True, text=True)
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"hapbridge sim exited {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return {"wall_time_s": wall, "realtime_factor": duration_s / wall}


def run(quick: bool) -> dict:
    steps = 2000 if quick else 20000
    costs = {}
    for n_m, n_s in SIZES:
        py = step_cost_us(n_m, n_s, steps if n_m * n_s <= 64 else steps // 10)
        costs[f"{n_m}x{n_s}"] = {"scalar_us": round(py, 3)}
        print(f"   {n_m}x{n_s}: both halves' port laws {py:8.2f} us", flush=True)
    duration = 4.0 if quick else 20.0
    rt_bare = realtime(duration, outputs=False, repeats=3 if quick else 5)
    rt_out = realtime(duration, outputs=True, repeats=1 if quick else 3)
    parts = outputs_breakdown(duration, repeats=1 if quick else 2)
    proc = cli_process(duration)
    print(f"   table3_4_case2, {duration:.0f} s simulated (best of repeats; real-time factor = simulated s / wall s):",
          flush=True)
    rows = [("loop only (summary realtime_factor)", rt_bare["loop_wall_time_s"], rt_bare["loop_realtime_factor"]),
            ("whole run, no outputs", rt_bare["total_wall_time_s"], rt_bare["total_realtime_factor"]),
            ("whole run, figures + rrd", rt_out["total_wall_time_s"], rt_out["total_realtime_factor"]),
            ("  same, first call (imports matplotlib, rerun)", rt_out["first_call_total_wall_time_s"],
             rt_out["first_call_total_realtime_factor"]),
            ("fresh CLI process, no outputs", proc["wall_time_s"], proc["realtime_factor"])]
    for label, wall, rtf in rows:
        print(f"     {label:48s} {wall:7.3f} s  {rtf:7.1f}x", flush=True)
    print(f"     (outside the loop without outputs: {rt_bare['overhead_outside_loop_s'] * 1e3:.1f} ms; "
          f"figures + rrd: {rt_out['output_time_s']:.2f} s = figures {parts['figures_s']:.2f} s "
          f"+ rrd {parts['rrd_s']:.2f} s)", flush=True)
    return {
        "step_cost_us": costs,
        "target_2x2_step_us": 10.0,
        "meets_2x2_target": costs["2x2"]["scalar_us"] <= 10.0,
        "scenario": str(SCENARIO.name),
        "realtime_factors": {
            "loop_only": rt_bare["loop_realtime_factor"],
            "whole_run_no_outputs": rt_bare["total_realtime_factor"],
            "whole_run_figures_rrd": rt_out["total_realtime_factor"],
            "whole_run_figures_rrd_first_call": rt_out["first_call_total_realtime_factor"],
            "fresh_cli_process_no_outputs": proc["realtime_factor"],
        },
        "realtime_no_outputs": rt_bare,
        "realtime_with_outputs": rt_out,
        "outputs_breakdown": parts,
        "cli_process_no_outputs": proc,
        "target_realtime_factor": 100.0,
        "meets_realtime_target": rt_bare["total_realtime_factor"] >= 100.0,
        "meets_realtime_target_loop_only": rt_bare["loop_realtime_factor"] >= 100.0,
    }
