"""Port identities, weighting checks and channel energy of control/tdpc.py."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hapbridge.control import tdpc
from hapbridge.errors import ConfigError

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
small = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)
b_vals = st.floats(min_value=0.1, max_value=20.0)
eps_vals = st.sampled_from([0.0, 0.3, 1.0, 1.5])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(v_m=small, f_mc=finite, b=b_vals, eps=eps_vals)
def test_master_identity_after_every_step(v_m, f_mc, b, eps):
    mp = tdpc.MasterPort(b_ns_per_m=b, eps=eps, mode="switching")
    f_m = mp.step(v_m, f_mc, 0.001)
    assert f_m == mp.f_mc + mp.f_pc
    assert mp.p_obs == pytest.approx(tdpc.master_observer(v_m, f_mc, b, eps), rel=1e-12, abs=1e-12)
    if mp.active:
        assert mp.p_obs < 0
        assert mp.f_pc == b * v_m
        rhs = (f_mc + b * v_m) ** 2 / (2 * b) - eps * f_mc ** 2 / (2 * b)
        scale = 1e-9 * (1 + f_mc ** 2 / b + b * v_m ** 2)
        assert mp.p_obs + v_m * mp.f_pc == pytest.approx(rhs, abs=scale)
        assert mp.dissipated_j >= 0
    else:
        assert mp.p_obs >= 0 and mp.f_pc == 0.0


@settings(max_examples=300, deadline=None, derandomize=True)
@given(v_sc=small, x_err=st.floats(-0.2, 0.2), v_s=small, b=b_vals, eps=eps_vals,
       kp=st.floats(0.0, 1000.0), kd=st.floats(0.0, 20.0))
def test_slave_identity_with_applied_force(v_sc, x_err, v_s, b, eps, kp, kd):
    sp = tdpc.SlavePort(b_ns_per_m=b, eps=eps, mode="switching", p_n_per_m=kp, d_ns_per_m=kd)
    sp.reset(0.0)
    f_s = sp.step(v_sc, -x_err, v_s, 0.001)
    f_tent = kd * (v_sc - v_s) + kp * x_err
    assert sp.f_tent == pytest.approx(f_tent, rel=1e-12, abs=1e-12)
    # The applied force is what the PD law gives on the commanded velocity (exact loop resolution).
    assert f_s == pytest.approx(kd * (sp.v_cmd - v_s) + kp * x_err, rel=1e-9, abs=1e-9)
    assert sp.p_obs == pytest.approx(tdpc.slave_observer(v_sc, f_s, b, eps), rel=1e-9, abs=1e-9)
    assert sp.x_cmd == pytest.approx(sp.v_cmd * 0.001, rel=1e-12, abs=1e-15)
    scale = 1e-9 * (1 + f_s ** 2 / b + b * v_sc ** 2)
    if sp.active:
        assert sp.v_pc == f_s / b
        rhs = (f_s - b * v_sc) ** 2 / (2 * b) - b * eps * v_sc ** 2 / 2
        assert sp.p_obs + sp.v_pc * f_s == pytest.approx(rhs, abs=scale)
        assert sp.dissipated_j >= 0
    else:
        assert sp.p_obs >= 0 and sp.v_pc == 0.0 and f_s == sp.f_tent


def test_slave_loop_resolution_keeps_drive():
    # The trap named in docs/tdpc.md: recomputing from v_sc - f_tent/b cancels the drive.
    sp = tdpc.SlavePort(b_ns_per_m=2.5, mode="switching", p_n_per_m=370.0, d_ns_per_m=2.5)
    f = sp.step(0.0, -0.01, 0.0, 0.001)        # x_cmd - x_s = 0.01, v_sc = 0: observer < 0
    assert sp.active
    assert f == pytest.approx(3.7 / (1 + 2.5 / 2.5))
    assert sp.v_pc == pytest.approx(f / 2.5)


def test_none_mode_never_acts_but_observes():
    mp = tdpc.MasterPort(2.5, 0.0, "none")
    f = mp.step(1.0, 0.5, 0.001)
    assert f == 0.5 and not mp.active and mp.p_obs < 0 and mp.dissipated_j == 0.0


def test_conventional_cancels_observer_and_shows_division_hazard():
    mp = tdpc.MasterPort(2.5, 0.0, "conventional")
    mp.step(1.0, 0.5, 0.001)
    assert mp.active and mp.p_obs + 1.0 * mp.f_pc == pytest.approx(0.0, abs=1e-12)
    # near zero velocity with eps > 1 the observer stays negative and the
    # division-based PC force grows like 1/v_m; at v_m = 0 it is not finite.
    mp = tdpc.MasterPort(2.5, 1.5, "conventional")
    forces = [abs(mp.step(v, 1.0, 0.001) - 1.0) for v in (1e-2, 1e-4, 1e-6)]
    assert forces[1] > 50 * forces[0] and forces[2] > 50 * forces[1]
    mp.step(0.0, 1.0, 0.001)
    assert not math.isfinite(mp.f_pc)
    sw = tdpc.MasterPort(2.5, 1.5, "switching")
    assert math.isfinite(sw.step(0.0, 1.0, 0.001)) and sw.f_pc == 0.0


def test_ieee_div():
    assert tdpc.ieee_div(1.0, 0.0) == math.inf
    assert tdpc.ieee_div(-1.0, 0.0) == -math.inf
    assert tdpc.ieee_div(1.0, -0.0) == -math.inf
    assert math.isnan(tdpc.ieee_div(0.0, 0.0))
    assert tdpc.ieee_div(3.0, 2.0) == 1.5


@pytest.mark.parametrize("kw", [dict(b_ns_per_m=0.0), dict(b_ns_per_m=-1.0), dict(eps=2.0), dict(eps=-0.1),
                                dict(mode="bogus"), dict(b_ns_per_m=math.nan)])
def test_port_rejects_bad_parameters(kw):
    with pytest.raises(ConfigError):
        tdpc.MasterPort(**kw)
    with pytest.raises(ConfigError):
        tdpc.SlavePort(**kw)


def test_weighted_sum():
    assert tdpc.weighted_sum([0.3, 0.7], [1.0, 2.0]) == pytest.approx(1.7)
    with pytest.raises(ValueError):
        tdpc.weighted_sum([0.3], [1.0, 2.0])


def test_check_weights_thesis_2m3s_fails_per_port_passes_aggregate():
    av = [[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]]
    af = [[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]]
    c = tdpc.check_weights(av, af, [2.5] * 2, [2.5] * 3)
    assert not c.per_port_ok and c.aggregate_ok
    assert c.per_port_values["slaves"] == pytest.approx([0.75, 1.02, 1.23])
    assert c.per_port_values["masters"] == pytest.approx([1.0, 1.0])
    # ports are numbered from 0: the thesis' slaves 2 and 3
    assert [n for n, _ in c.violations] == ["slave 1", "slave 2"]
    assert "slave 1" in c.message and "1.02" in c.message and "1.23" in c.message


@pytest.mark.parametrize("a,o", [(0.5, 0.5), (0.7, 0.1)])
def test_check_weights_thesis_2x2_examples_pass(a, o):
    w = [[a, o], [o, a]]
    c = tdpc.check_weights(w, w, [2.5, 2.5], [2.5, 2.5])
    assert c.per_port_ok and c.aggregate_ok
    assert c.per_port_values["masters"] == pytest.approx([1.0, 1.0])


def test_check_weights_unequal_b_and_shapes():
    # slave 0 with b = 5 against masters with b = 2.5: 2 * 2 * 0.25 * 2 = 2 > 1
    c = tdpc.check_weights([[0.5, 0.5], [0.5, 0.5]], [[0.5, 0.5], [0.5, 0.5]], [2.5, 2.5], [5.0, 2.5])
    assert not c.per_port_ok and ("slave 0", pytest.approx(2.0)) in [(n, v) for n, v in c.violations]
    with pytest.raises(ConfigError, match="alpha_v"):
        tdpc.check_weights([[0.5, 0.5]], [[0.5], [0.5]], [2.5, 2.5], [2.5, 2.5])


def _halves(av, af, mode, eps=0.0):
    """The two TDPC halves of a channel, their port laws called directly (no devices)."""
    from hapbridge.bridge.config import ControllerConfig
    from hapbridge.bridge.runtime.ports import TdpcMasterHalf, TdpcSlaveHalf

    n_s, n_m = np.shape(av)

    def ctrl(n_local, n_remote):
        return ControllerConfig(np.asarray(av), np.asarray(af), (2.5,) * n_local, (2.5,) * n_remote, mode, eps,
                                (tdpc.P_N_PER_M,) * n_s, (tdpc.D_NS_PER_M,) * n_s)

    return TdpcMasterHalf(ctrl(n_m, n_s), [None] * n_m, None), TdpcSlaveHalf(ctrl(n_s, n_m), [None] * n_s, None)


def _weights(rng, n_m, n_s):
    av = rng.uniform(0, 1, (n_s, n_m))
    af = rng.uniform(0, 1, (n_m, n_s))
    av /= np.sqrt(n_m * (av ** 2).sum(axis=0, keepdims=True))  # column sums -> per-port value 1
    af /= np.sqrt(n_s * (af ** 2).sum(axis=0, keepdims=True))
    return av, af


def _random_channel_run(rng, n_m, n_s, mode, steps=400, delay_steps=7):
    """Both halves on arbitrary port signals, each receiving the other's sample ``delay_steps``
    late; returns the channel energy (both sites' local power summed), f_m, f_s and the halves."""
    av, af = _weights(rng, n_m, n_s)
    master, slave = _halves(av, af, mode)
    vm_hist = rng.normal(0, 0.3, (steps, n_m))
    xs = rng.normal(0, 0.05, (steps, n_s))
    vs = rng.normal(0, 0.3, (steps, n_s))
    fs_hist = np.zeros((steps, n_s))
    fm_hist = np.zeros((steps, n_m))
    energy, e = [], 0.0
    for k in range(steps):
        kd = k - delay_steps
        fd = list(fs_hist[kd]) if kd >= 0 else [0.0] * n_s
        vd = list(vm_hist[kd]) if kd >= 0 else [0.0] * n_m
        master.power_w = slave.power_w = 0.0
        for i in range(n_m):
            fm_hist[k, i] = -master.port_law(i, 0.0, float(vm_hist[k, i]), fd, 1.0, 0.001)
        for j in range(n_s):
            fs_hist[k, j] = slave.port_law(j, float(xs[k, j]), float(vs[k, j]), vd, 1.0, 0.001)
        e += (master.power_w + slave.power_w) * 0.001
        energy.append(e)
    return np.array(energy), fm_hist, fs_hist, (master, slave)


@pytest.mark.parametrize("n_m,n_s", [(1, 1), (2, 3), (4, 2)])
def test_the_halves_are_their_ports_fed_with_the_weighted_sums(n_m, n_s):
    """One copy of the law: the halves' outputs are the ports' own, exactly, fed with
    (3.30), (3.31), what they send is v_m and f_s, their power is (3.26), and the ports'
    observers are the formulas (3.39), (3.40)."""
    for mode in tdpc.MODES:
        e, fm_hist, fs_hist, (mh, sh) = _random_channel_run(np.random.default_rng(3), n_m, n_s, mode, steps=300,
                                                            delay_steps=5)
        rng = np.random.default_rng(3)
        av, af = _weights(rng, n_m, n_s)
        vm_hist = rng.normal(0, 0.3, (300, n_m))
        xs = rng.normal(0, 0.05, (300, n_s))
        vs = rng.normal(0, 0.3, (300, n_s))
        masters = [tdpc.MasterPort(2.5, 0.0, mode) for _ in range(n_m)]
        slaves = [tdpc.SlavePort(2.5, 0.0, mode) for _ in range(n_s)]
        fs_own = np.zeros((300, n_s))
        e_own = 0.0
        for k in range(300):
            fd = fs_own[k - 5] if k >= 5 else np.zeros(n_s)
            vd = vm_hist[k - 5] if k >= 5 else np.zeros(n_m)
            power = 0.0
            for i, port in enumerate(masters):
                f_mc = float(np.dot(af[i], fd))
                f_m = port.step(vm_hist[k, i], f_mc, 0.001)
                assert f_m == pytest.approx(fm_hist[k, i], rel=1e-12, abs=1e-15)
                assert port.p_obs == pytest.approx(tdpc.master_observer(vm_hist[k, i], f_mc, 2.5), rel=1e-9, abs=1e-12)
                power += vm_hist[k, i] * f_m
            for j, port in enumerate(slaves):
                v_sc = float(np.dot(av[j], vd))
                fs_own[k, j] = port.step(v_sc, xs[k, j], vs[k, j], 0.001)
                # observed with the applied force (switching) or the tentative one (conventional, none)
                f_obs = port.f_s if mode == "switching" else port.f_tent
                assert port.p_obs == pytest.approx(tdpc.slave_observer(v_sc, f_obs, 2.5), rel=1e-9, abs=1e-12)
                power -= port.v_cmd * fs_own[k, j]
            e_own += power * 0.001
        np.testing.assert_allclose(fs_own, fs_hist, rtol=1e-12, atol=1e-15)
        assert mh.sent == list(vm_hist[-1]) and sh.sent == list(fs_hist[-1])
        assert e[-1] == pytest.approx(e_own, rel=1e-9, abs=1e-12)
        assert [p.dissipated_j for p in slaves] == pytest.approx([p.dissipated_j for p in sh.ports], rel=1e-12)


@pytest.mark.parametrize("n_m,n_s", [(1, 1), (2, 2), (3, 2), (4, 4)])
def test_channel_energy_nonnegative_for_arbitrary_port_signals(n_m, n_s):
    # Any master velocities and slave states (not even a physical plant): with
    # an integer-sample constant delay and per-port weights, E >= 0 exactly in
    # discrete time (telescoping stored-energy sum). Without PCs it goes negative.
    e, _, _, _ = _random_channel_run(np.random.default_rng(n_m * 10 + n_s), n_m, n_s, "switching", steps=1500)
    assert e.min() >= -1e-12
    e0, _, _, _ = _random_channel_run(np.random.default_rng(n_m * 10 + n_s), n_m, n_s, "none", steps=1500)
    assert e0.min() < -1e-3


@settings(max_examples=300, deadline=None, derandomize=True)
@given(v_m=small.filter(lambda v: abs(v) > 1e-6), f_mc=finite, b=b_vals)
def test_master_feels_damping_when_returned_force_is_small(v_m, f_mc, b):
    # docs/tdpc.md: with eps = 0 the master PO is negative iff |f_mc + b v_m| < sqrt(2) b |v_m|
    mp = tdpc.MasterPort(b, 0.0, "switching")
    mp.step(v_m, f_mc, 0.001)
    lhs, rhs = abs(f_mc + b * v_m), math.sqrt(2) * b * abs(v_m)
    if abs(lhs - rhs) > 1e-9 * (1 + rhs + abs(f_mc)):
        assert mp.active == (lhs < rhs)


def test_reset_rebases_x_cmd_and_keeps_dissipation():
    sp = tdpc.SlavePort(2.5, 0.0, "switching")
    for _ in range(10):
        sp.step(0.1, 0.0, 0.0, 0.001)
    assert sp.x_cmd > 0
    d = sp.dissipated_j
    sp.reset(0.3)
    assert sp.x_cmd == 0.3 and sp.v_pc == 0.0 and not sp.active and sp.dissipated_j == d
    # right after a reset at the slave's position the PD force is only the damping term
    assert sp.step(0.0, 0.3, 0.2, 0.001) == pytest.approx(-2.5 * 0.2 * (sp.gain if sp.active else 1.0))
    mp = tdpc.MasterPort(2.5, 0.0, "switching")
    mp.step(1.0, 0.5, 0.001)
    d = mp.dissipated_j
    mp.reset()
    assert mp.f_pc == 0.0 and not mp.active and mp.dissipated_j == d > 0


def test_weight_check_enforce():
    av = [[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]]
    af = [[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]]
    c = tdpc.check_weights(av, af, [2.5] * 2, [2.5] * 3)
    with pytest.raises(ConfigError) as ei:
        c.enforce()
    assert ei.value.key == "controller.alpha_f" and "slave 1 gives 1.02" in str(ei.value)
    assert "1.23" in c.enforce("aggregate") and "running anyway" in c.enforce("aggregate")
    bad = tdpc.check_weights([[1.0, 1.0], [1.0, 1.0]], [[0.5, 0.5], [0.5, 0.5]], [2.5] * 2, [2.5] * 2)
    with pytest.raises(ConfigError) as ei:
        bad.enforce("aggregate")         # fails (3.36) as well: refused under either condition
    assert ei.value.key == "controller.alpha_v"
    assert tdpc.check_weights([[0.5, 0.5]] * 2, [[0.5, 0.5]] * 2, [2.5] * 2, [2.5] * 2).enforce() is None
