"""Cost of one site step, this tree and a baseline commit side by side.

The master site of ``configs/sim_master.toml`` (2 point-mass ports, switching
TDPC) is stepped on a fake clock (1 ms per step, no sleeping, no threads);
per step the bench measures the whole ``Site.step`` and the time spent inside
the doubles' physics (``PointMassDevice._advance``, wrapped), so "step without
physics" is what the site itself costs: device interface, channel, supervisor,
frame, record row. The baseline is the tree before the restructuring
(:data:`BASELINE`), exported with ``git archive`` and imported from there in its
own process; the two run alternately, several rounds, so both see
the same machine load.

Target: site step without the double's physics <= 50 us p50 for 2
ports on this 2-core machine).

Run: ``python -m bench.run site`` (``--quick`` for fewer steps).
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

BASELINE = os.environ.get("HAPBRIDGE_BENCH_BASELINE", "ef7c022")
"""The tree compared with this one: by default the last commit before the layout
restructuring (``HAPBRIDGE_BENCH_BASELINE=<commit>`` compares with another)."""

_MEASURE = r'''
import json, sys, time, tomllib
from pathlib import Path
import numpy as np
from hapbridge.drivers import registry
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices import point_mass
from hapbridge.bridge.config import parse_site_config
try:
    from hapbridge.bridge.runtime.site import Site
    from hapbridge.bridge.runtime.sender import Outbox
except ImportError:  # the tree before the restructuring
    from hapbridge.bridge.site import Outbox, Site
import hapbridge
root = Path(hapbridge.__file__).parent
data = tomllib.loads((root / "configs" / "sim_master.toml").read_text())
data["monitor"] = {"rerun": "off"}
cfg = parse_site_config(data, source=Path("bench.toml"), overrides={"out_dir": "/tmp/hb-bench-unused"})
clock = FakeClock(1_000_000_000)
devices = [registry.create(d.type, d.options, clock=clock) for d in cfg.devices]
for dev in devices:
    dev.open(); dev.activate()
site = Site(cfg, devices, Outbox(), clock=clock)
phys = [0]
orig = point_mass.PointMassDevice._advance
def advance(self):
    t = time.perf_counter_ns(); orig(self); phys[0] += time.perf_counter_ns() - t
point_mass.PointMassDevice._advance = advance
steps, warm = int(sys.argv[1]), 500
tot = np.zeros(steps); ph = np.zeros(steps)
q = site.outbox.q
for k in range(steps + warm):
    clock.advance_ns(1_000_000)
    phys[0] = 0
    t0 = time.perf_counter_ns()
    site.step(clock(), 0)
    t1 = time.perf_counter_ns()
    q.clear()
    if k % 400 == 0:
        site.recorder.take()
    if k >= warm:
        tot[k - warm] = t1 - t0; ph[k - warm] = phys[0]
tot *= 1e-3; ph *= 1e-3
own = tot - ph
print(json.dumps({"step_us": {"p50": float(np.median(tot)), "p99": float(np.percentile(tot, 99))},
                  "physics_us": {"p50": float(np.median(ph))},
                  "step_without_physics_us": {"p50": float(np.median(own)), "p99": float(np.percentile(own, 99))}}))
'''


def _run_one(pythonpath: str | None, steps: int) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(steps)], capture_output=True, text=True, env=env,
                         cwd="/", timeout=600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}")
    return json.loads(out.stdout)


def run(quick: bool) -> dict:
    steps = 3000 if quick else 20000
    rounds = 2 if quick else 4
    with tempfile.TemporaryDirectory(prefix="hb-bench-site-") as tmp:
        pkgs = str(export_tree(BASELINE, Path(tmp)))
        results = {"baseline": [], "this_tree": []}
        for _ in range(rounds):
            results["baseline"].append(_run_one(pkgs, steps))
            results["this_tree"].append(_run_one(None, steps))
    summary = {}
    for name, rs in results.items():
        summary[name] = {key: {q: float(np.median([r[key][q] for r in rs])) for q in rs[0][key]} for key in rs[0]}
        s = summary[name]
        print(f"   {name:9s}: step p50 {s['step_us']['p50']:6.1f} us (physics {s['physics_us']['p50']:5.1f} us); "
              f"without physics p50 {s['step_without_physics_us']['p50']:5.1f} us, "
              f"p99 {s['step_without_physics_us']['p99']:5.1f} us")
    target = summary["this_tree"]["step_without_physics_us"]["p50"] <= 50.0
    print(f"   target: site step without physics <= 50 us p50 for 2 ports: {'met' if target else 'NOT met'}")
    return {"baseline_commit": BASELINE, "steps_per_round": steps, "rounds": rounds, "sites": summary,
            "rounds_raw": results, "target_met": target, "load_average": os.getloadavg()}
