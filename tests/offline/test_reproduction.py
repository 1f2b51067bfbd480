"""Reproduction of the thesis' chapter-3 claims on every shipped scenario (full length).

Without PCs the channel energy goes negative and the contact oscillates; with
the switching PCs E(t) >= 0 throughout and the slaves stay at the wall with a
bounded contact force; the conventional (division-based) PCs show their hazard
near zero velocity.
"""

from pathlib import Path

import numpy as np
import pytest

from hapbridge.offline import tdpc as sim_tdpc
from hapbridge.validate import load_toml

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _data(name):
    return load_toml(SCENARIOS / f"{name}.toml")


def _run(data, **over):
    sc = sim_tdpc.load_scenario(data, overrides=over)
    res = sim_tdpc.simulate(sc)
    return sc, res, sim_tdpc.summarize(sc, res)


_CACHE = {}


def _run_shipped(name, controller):
    """A shipped case with a controller, run once per test session (read-only results)."""
    if (name, controller) not in _CACHE:
        _CACHE[name, controller] = _run(_data(name), controller=controller)
    return _CACHE[name, controller]


SHIPPED = ["table3_2_case0", "table3_2_case1", "table3_2_case2", "table3_4_case0", "table3_4_case1",
           "table3_4_case2", "experiment_set1_foam", "experiment_set2_aluminium"]


def test_every_case_is_shipped():
    for name in SHIPPED:
        assert sim_tdpc.load_scenario(_data(name)).steps > 0


@pytest.mark.parametrize("name", SHIPPED)
def test_reproduction(name):
    data = _data(name)
    # the file's own controller: case 0 files ship without PCs, the others with switching PCs
    assert data["controller"]["mode"] == ("none" if name.endswith("case0") else "switching")
    x_w = data["environment"]["position_m"]
    # without PCs: the energy goes negative and the contact oscillates
    _, _, s0 = _run_shipped(name, "none")
    assert s0["channel_energy_min_j"] < -1e-4
    for sl in s0["slaves"]:
        assert sl["contact_force_last_quarter_std_n"] > 0.1 or sl["contact_transitions"] > 10
    # with the switching PCs: E >= 0 throughout, contact bounded near the wall
    sc, res, s1 = _run_shipped(name, "switching")
    assert s1["nonfinite_values"] == 0
    assert s1["channel_energy_min_j"] >= -1e-9
    assert np.all(res.signals["energy_j"] >= -1e-9)
    for sl, sl0 in zip(s1["slaves"], s0["slaves"]):
        assert sl["position_max_m"] < x_w + 0.002
        assert sl["contact_force_peak_n"] < 0.5 * sl0["contact_force_peak_n"]
    for m in s1["masters"]:
        assert m["pc_gain_peak_ns_per_m"] == pytest.approx(2.5)     # a damper b, never more


def test_ramp_case_slaves_settle_at_the_wall():
    _, res, s = _run_shipped("table3_2_case1", "switching")
    for j, sl in enumerate(s["slaves"]):
        assert sl["position_final_m"] == pytest.approx(0.5, abs=1e-3)
        assert sl["contact_force_last_quarter_std_n"] < 1e-3
        # held by the series damper: the contact force is b * v_sc at the ramp speed
        assert sl["contact_force_final_n"] == pytest.approx(2.5 * 0.05, rel=0.05)


@pytest.mark.parametrize("name", ["table3_4_case1", "table3_4_case2"])
def test_conventional_division_hazard_near_zero_velocity(name):
    _, res, s = _run_shipped(name, "conventional")
    _, _, sw = _run_shipped(name, "switching")
    for m, msw in zip(s["masters"], sw["masters"]):
        # dividing the observer by a velocity close to zero: an equivalent
        # damping thousands of times b, where the switching PC is exactly b
        assert m["pc_divisor_min_abs_m_per_s"] < 1e-3
        assert m["pc_gain_peak_ns_per_m"] > 1000 * msw["pc_gain_peak_ns_per_m"]
    # and it is reported, not hidden
    assert all(sl["pc_gain_peak_m_per_ns"] > 100 for sl in s["slaves"])


def test_conventional_slave_never_starts_under_constant_delay():
    # With eps = 0 and K_d = b the division-based slave PC cancels a fresh
    # velocity command exactly (v_pc = -P_obs/f = v_sc): the slaves stay put.
    _, _, s = _run(_data("table3_2_case2"), controller="conventional")
    assert all(abs(sl["position_max_m"]) < 1e-9 for sl in s["slaves"])


