"""The ARC channel's two sites on a fake clock (thesis chapter 7 across the bridge):
what each half computes, what crosses the link, and what the person's hand and the
held object get when the link goes, a device fails or the two configs disagree."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapbridge.bridge.config import parse_site_config
from hapbridge.bridge.net import protocol
from hapbridge.control.arc.estimator import environment_force
from hapbridge.errors import ConfigError

from .harness import Pair, load_template

P = 1_000_000
DELAY_S = 0.05  # emulated each way: short, so the runs stay short


def _templates(delay_s: float = DELAY_S, watchdog_ms: float = 100.0):
    m, s = load_template("master", "arc"), load_template("slave", "arc")
    for d, direction in ((m, "backward"), (s, "forward")):
        d["monitor"] = {"rerun": "off"}
        d["delay"] = {direction: {"kind": "constant", "value_s": delay_s}}
        d["safety"]["watchdog_ms"] = watchdog_ms
    return m, s


@pytest.fixture(scope="module")
def converged():
    """One pair run for 4 s (records of both sites)."""
    m, s = _templates()
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(4000)
    return p, p.records("master"), p.records("slave")


def test_what_crosses_the_link_is_the_master_position_one_way_and_theta_e_hat_the_other(converged):
    p, (dm, cm), (ds, cs) = converged
    assert len(p.master.half.sent) == len(protocol.ARC_MASTER_VALUES) == 2
    assert len(p.slave.half.sent) == len(protocol.ARC_SLAVE_VALUES) == 11
    assert p.master.receiver.n_values == 11 and p.slave.receiver.n_values == 2
    # the slave's reference input is the master position one forward delay (+ network, + a period) earlier
    k = np.arange(3000, 4000)
    lag = int(round((DELAY_S + 0.0003) * 1000)) + 1
    np.testing.assert_allclose(ds[k, cs["x_recv0_m"]], dm[k - lag, cm["x_m0_m"]], atol=1e-12)
    np.testing.assert_allclose(ds[k, cs["x_recv1_m"]], dm[k - lag, cm["x_m1_m"]], atol=1e-12)
    # the master received the slave's estimate one backward delay later, and its measured force only to record it
    np.testing.assert_allclose(dm[k, cm["theta_K_e1_n_per_m"]], ds[k - lag, cs["theta_K_e1_n_per_m"]], atol=1e-12)
    np.testing.assert_allclose(dm[k, cm["f_recv0_n"]], ds[k - lag, cs["f_e0_n"]], atol=1e-12)
    assert np.isfinite(dm[1:, [cm[c] for c in p.master.half.columns]]).all()
    finite_cols = [cs[c] for c in p.slave.half.columns if c != "internal_force_n"]
    assert np.isfinite(ds[1:, finite_cols]).all()


def test_the_master_predicts_the_force_its_own_motion_meets_without_the_link_delay(converged):
    """f_hat = theta_e_hat^T phi_e(k_m x_m, k_m x_m_dot) is within a few percent of F_e_ref
    (the truth on the same motion) and in phase with it, while the received force is
    two one-way delays behind F_e_ref (the object follows one delay late, its force comes back one later)."""
    p, (dm, cm), (ds, cs) = converged
    theta = p.slave.plant.team.theta_e_true()
    k_m = p.master.half.k_m
    k = np.arange(2000, 4000)
    x = dm[k][:, [cm["x_m0_m"], cm["x_m1_m"]]]
    v = dm[k][:, [cm["v_m0_m_s"], cm["v_m1_m_s"]]]
    ref = np.array([environment_force(theta, k_m * xi, k_m * vi) for xi, vi in zip(x, v)])
    f_hat = dm[k][:, [cm["f_hat0_n"], cm["f_hat1_n"]]]
    f_recv = dm[k][:, [cm["f_recv0_n"], cm["f_recv1_n"]]]
    scale = np.sqrt(np.mean(ref ** 2))
    err_pred = np.sqrt(np.mean((f_hat - ref) ** 2)) / scale
    err_recv = np.sqrt(np.mean((f_recv - ref) ** 2)) / scale
    assert err_pred < 0.1, err_pred
    assert err_recv > 3 * err_pred  # the raw force is late: the prediction is what removes the delay


def test_a_stale_estimate_ramps_the_predicted_force_out_and_back_in_without_a_step():
    m, s = _templates()
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(2000)
    p.s2m.cut = True                      # the slave's frames stop reaching the master (a cut, a frozen slave)
    p.step(500)
    p.s2m.cut = False
    p.step(700)
    dm, cm = p.records("master")
    g = dm[:, cm["remote_gain"]]
    fe = dm[:, [cm["f_env0_n"], cm["f_env1_n"]]]
    fresh = dm[:, cm["fresh_samples"]] > 0
    last = int(np.flatnonzero(fresh[:2540])[-1])        # the last fresh estimate sent before the cut
    out_by = last + 100 + 20 + 1                         # watchdog + ramp + one period (ms = steps)
    assert np.all(g[out_by:out_by + 200] == 0.0) and np.all(fe[out_by:out_by + 200] == 0.0)
    assert np.all(np.diff(g[1500:]) >= -1.0 / 20 - 1e-12)        # never faster than the ramp
    # the force driving the target never steps: per period it changes by at most what the ramp and the motion give
    step = np.abs(np.diff(fe[1500:], axis=0)).max()
    assert step < 0.1 * np.abs(fe[1500:]).max()
    assert g[-1] == 1.0 and np.abs(fe[-1]).max() > 0                       # recovered, ramped back in
    kinds = [k for _, k, _ in p.master.sup.events]
    assert "watchdog_trip" in kinds and "watchdog_recover" in kinds


def test_a_stale_master_position_freezes_the_object_reference_and_the_team_holds_the_object():
    m, s = _templates()
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(2000)
    p.m2s.cut = True                      # the master's frames stop (a cut, a frozen or killed master)
    p.step(600)
    p.m2s.cut = False
    p.step(800)
    ds, cs = p.records("slave")
    x_in = ds[:, [cs["x_in0_m"], cs["x_in1_m"]]]
    x_o = ds[:, [cs["x_o0_m"], cs["x_o1_m"]]]
    g = ds[:, cs["remote_gain"]]
    held = np.flatnonzero(g[2000:] == 0.0) + 2000   # (g is also 0 before the first sample)
    assert held.size > 300
    a, b = held[0], held[-1]
    # frozen reference while the position is stale, the object held near it (the team keeps holding, never drops it)
    assert np.ptp(x_in[a:b + 1], axis=0).max() < 1e-12
    k_m = p.slave.half.k_m                  # x_in is in master units, the object in object units
    assert np.abs(x_o[a + 100:b + 1] - k_m * x_in[a]).max() < 2e-3
    assert np.isfinite(ds[:, cs["tau_max_nm"]]).all() and ds[a:b + 1, cs["tau_max_nm"]].min() > 1.0
    assert (ds[a:b + 1, cs["estimator_state"]].astype(int) & 4).all()    # the holding bit went to the master
    # recovery: the reference input never moves faster than the speed limit
    v_lim = p.slave.cfg.safety.max_reference_speed_m_s / p.slave.half.k_m
    dx = np.linalg.norm(np.diff(x_in, axis=0), axis=1) / 1e-3
    assert dx.max() <= v_lim * (1 + 1e-9)
    assert g[-1] == 1.0
    assert np.abs(x_o[-100:] - ds[-100:, [cs["x_od0_m"], cs["x_od1_m"]]]).max() < 5e-3


def test_an_unplugged_master_sends_nothing_its_command_ramps_out_and_the_slaves_hold():
    m, s = _templates()
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(1500)
    dev = p.master.devices[0]
    dev.disconnect()
    p.step(600)
    dm, cm = p.records("master")
    ds, cs = p.records("slave")
    cmd = np.linalg.norm(dm[:, [cm["cmd0_n"], cm["cmd1_n"]]], axis=1)
    assert np.all(cmd[1500 + 40:] == 0.0)                   # ramped out (slew-limited, never stepped)
    assert p.master.samples_held_back >= 590                  # nothing sent while faulted
    assert ds[-300:, cs["remote_gain"]].max() == 0.0          # the slave saw the position go stale and holds
    assert np.ptp(ds[-300:, cs["x_in0_m"]]) == 0.0


def test_a_peer_with_another_k_m_is_never_adopted():
    m, s = _templates()
    s["controller"]["k_m"] = 12.0
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(400)
    assert p.master.receiver.peer_boot is None and p.slave.receiver.peer_boot is None
    assert p.master.receiver.peer_mismatch > 0 and p.slave.receiver.peer_mismatch > 0
    assert p.master.sup.safe and p.slave.sup.safe
    dm, cm = p.records("master")
    assert np.all(dm[:, cm["f_env0_n"]] == 0.0)


def test_the_cartesian_model_runs_a_device_without_a_model_on_two_axes():
    """A point-mass device with three axes and a handle force sensor stands in for a Falcon or an
    Omni with a load cell: the Cartesian ARC master drives two axes and holds the third."""
    m, s = _templates()
    m["controller"]["master"] = {"model": "cartesian", "mass_initial_kg": [0.1, 0.1], "mass_min_kg": [0.01, 0.01],
                                 "mass_max_kg": [2.0, 2.0], "k_p_ns_per_m": [5.0, 5.0], "k_m1_per_s": [50.0, 50.0]}
    m["devices"] = [{"name": "pm", "type": "point-mass", "axes": [0, 1], "signs": [1, 1], "max_force_n": 5.0,
                     "options": {"dof": 3, "mass_kg": 0.3, "force_sensor": True,
                                 "operator": {"stiffness_n_per_m": 30.0, "damping_ns_per_m": 2.0,
                                              "reference": {"kind": "sine", "amplitude_m": 0.002,
                                                            "omega_rad_per_s": 3.0}}}}]
    p = Pair(m, s, net_delay_ns=300_000)
    p.step(2000)
    dm, cm = p.records("master")
    assert np.isfinite(dm[:, [cm[c] for c in p.master.half.columns]]).all()
    assert np.abs(dm[1000:, cm["x_m0_m"]]).max() > 1e-4      # the operator moves it ...
    assert p.master.half.law.theta != [0.1, 0.1, 0.0, 0.0]   # ... and the model adapts
    assert p.slave.receiver.peer_boot is not None and p.slave.sup.safe is False


# --- site configs that mix the channels -------------------------------------------------


def _cfg(data: dict):
    return parse_site_config(data, overrides={"out_dir": "/tmp/hb-unused"})


@pytest.mark.parametrize("role, edit, key", [
    ("master", lambda d: d["controller"].update(alpha_v=[[1.0]], alpha_f=[[1.0]]), "controller.alpha_v"),
    ("slave", lambda d: d["controller"].update(eps=1.0), "controller.eps"),
    ("master", lambda d: d.update(plant={"kind": "mobile-team"}), "plant"),
    ("master", lambda d: d["controller"].update(estimator={}), "controller.estimator"),
    ("slave", lambda d: d["controller"].update(master={}), "controller.master"),
    ("slave", lambda d: d.update(devices=[{"name": "x", "type": "point-mass", "port": 0}]), "devices"),
    ("master", lambda d: d["devices"].append(dict(d["devices"][0], name="second")), "devices"),
    ("master", lambda d: d["devices"][0].update(axis=0), "devices[0].axis"),
    ("master", lambda d: d["devices"][0].update(axes=[0, 0]), "devices[0].axes"),
    ("master", lambda d: d["devices"][0].update(signs=[1, 2]), "devices[0].signs"),
    ("master", lambda d: d["controller"]["master"].update(model="cartesian"), "controller.master.home_q_rad"),
    ("master", lambda d: d["controller"].update(k_m=-1.0), "controller.k_m"),
    ("slave", lambda d: d["plant"].pop("graph"), "plant.graph"),
    ("slave", lambda d: d["plant"]["robots"].pop(), "plant.object.grasp_points_m"),
    ("slave", lambda d: d["plant"]["environment"].update(stiffness_n_per_m=[1.0, math.nan]),
     "plant.environment.stiffness_n_per_m"),
    ("slave", lambda d: d["safety"].update(max_reference_speed_m_s=0.0), "safety.max_reference_speed_m_s"),
])
def test_a_config_that_mixes_the_channels_or_the_sites_is_refused_naming_the_key(role, edit, key):
    m, s = _templates()
    d = m if role == "master" else s
    edit(d)
    with pytest.raises(ConfigError) as e:
        _cfg(d)
    assert e.value.key == key, str(e.value)


def test_a_tdpc_config_refuses_the_arc_tables():
    d = load_template("master")
    d["controller"]["target"] = {"mass_kg": [1.0, 1.0]}
    with pytest.raises(ConfigError) as e:
        _cfg(d)
    assert e.value.key == "controller.target"
    d = load_template("slave")
    d["plant"] = {"kind": "mobile-team"}
    with pytest.raises(ConfigError) as e:
        _cfg(d)
    assert e.value.key == "plant"


def test_the_shipped_arc_configs_load():
    m, s = (_cfg(load_template(r, "arc")) for r in ("master", "slave"))
    assert m.channel == s.channel == "arc" and m.controller.k_m == s.controller.k_m
    assert m.devices[0].axes == (0, 1) and s.plant.team.n_robots == 3 and s.devices == ()
