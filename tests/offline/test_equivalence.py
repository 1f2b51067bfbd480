"""One implementation of each channel: what ``hapbridge sim`` runs is what two site daemons run.

A scenario is run by ``hapbridge sim`` (which writes the two site configs it stepped,
``master.toml`` and ``slave.toml``); the same two files are then read as a daemon reads them
and run as two sites in one process on a fake clock (the test harness: devices from the
registry, the receivers with the configs' emulated delays, every frame encoded, sent as bytes
through the in-process link -- delivered on its own thread -- with no network delay and
decoded, the HELLOs exchanged before the first step). Every per-step
record of both sites -- the commands to every device, what each site sent, every law's output
and state -- must agree to 1e-12 (relative), the NaN of a held value at the same steps.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from hapbridge import cli
from hapbridge.offline import arc as sim_arc
from hapbridge.offline import tdpc as sim_tdpc
from hapbridge.validate import load_toml

from ..bridge.runtime.harness import Pair

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _daemons(out: Path, steps: int) -> dict:
    """The two written site configs as two sites on a fake clock; their records per role."""
    data = {r: tomllib.loads((out / f"{r}.toml").read_text()) for r in ("master", "slave")}
    p = Pair(data["master"], data["slave"], net_delay_ns=0, prime=True, link=True)
    try:
        p.step(steps)
        assert p.m2s.sent > steps // 2 and p.s2m.sent > steps // 2           # the samples went through the link
        return {r: p.records(r) for r in ("master", "slave")}
    finally:
        p.close()


def _same(sim: dict, daemons: dict, commands: dict) -> None:
    for role in ("master", "slave"):
        (a, ca), (b, cb) = sim[role], daemons[role]
        assert ca == cb and a.shape == b.shape, role
        for c in commands[role]:
            assert np.isfinite(a[:, ca[c]]).any() and np.abs(a[:, ca[c]]).max() > 0, (role, c)   # a real command
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, equal_nan=True, err_msg=role)


@pytest.mark.parametrize("name,duration", [("table3_4_case2", 2.0), ("experiment_set2_aluminium", 1.5)])
def test_tdpc_sim_runs_what_two_daemons_run(tmp_path, name, duration):
    """Varying delays, 2 masters and 3 slaves at a wall (table 3.4 case 2); constant delay with
    the doubles' velocity estimate (experiment set 2)."""
    assert cli.main(["sim", str(SCENARIOS / f"{name}.toml"), "--out", str(tmp_path), "--duration", str(duration),
                     "--no-figures", "--no-rrd"]) == 0
    sc = sim_tdpc.load_scenario(load_toml(SCENARIOS / f"{name}.toml"), source=SCENARIOS / f"{name}.toml",
                                overrides={"duration_s": duration})
    res = sim_tdpc.simulate(sc)
    daemons = _daemons(tmp_path, sc.steps)
    commands = {r: [f"cmd_n[{i}]" for i in range(n)] for r, n in (("master", sc.n_m), ("slave", sc.n_s))}
    _same(res.records, daemons, commands)
    assert res.signals["active_m"].any() and res.signals["active_s"].any()        # the PCs acted
    assert np.nanmax(res.signals["f_e"]) > 0                                       # and the slaves met the wall


def test_arc_sim_runs_what_two_daemons_run(tmp_path):
    """Chapter 7 (ch7_smms, 0.5 s each way): 1.6 s, so each site used the other's samples
    (the estimate reached the master, the master's motion the team) for a while."""
    duration = 1.6
    path = SCENARIOS / "ch7_smms.toml"
    assert cli.main(["sim", str(path), "--out", str(tmp_path), "--duration", str(duration), "--no-figures",
                     "--no-rrd"]) == 0
    sc = sim_arc.parse_scenario(load_toml(path), {"duration_s": duration}, base_dir=path.parent)
    pair = sim_arc.Lockstep.from_configs(*sim_arc.site_configs(sc))
    run = pair.run(int(round(duration / sc.dt_s)))
    sim = {r: (np.concatenate(run[r]), {c: i for i, c in enumerate(site.columns)})
           for r, site in (("master", pair.master), ("slave", pair.slave))}
    daemons = _daemons(tmp_path, run["steps"])
    _same(sim, daemons, {"master": ["cmd0_n", "cmd1_n", "f_env1_n"], "slave": ["tau_max_nm", "u_s1_n"]})
    (dm, cm) = sim["master"]
    assert (dm[:, cm["remote_gain"]] == 1.0).sum() > 500                   # the prediction drove the target
