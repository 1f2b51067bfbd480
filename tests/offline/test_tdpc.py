"""The chapter-3 scenario runner: CLI errors, outputs, thesis reproduction, closed forms."""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapbridge import cli
from hapbridge.control import tdpc
from hapbridge.offline import tdpc as sim_tdpc
from hapbridge.sim_devices.models import FreeSpace, Wall
from hapbridge.sim_devices.clock import FakeClock
from hapbridge.sim_devices.point_mass import PointMassDevice
from hapbridge.validate import load_toml

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
CASE2 = SCENARIOS / "table3_4_case2.toml"


def _data(name):
    return load_toml(SCENARIOS / f"{name}.toml")


def _run(data, **over):
    sc = sim_tdpc.load_scenario(data, overrides=over)
    res = sim_tdpc.simulate(sc)
    return sc, res, sim_tdpc.summarize(sc, res)


# --- CLI -----------------------------------------------------------------------


def _write(tmp_path, data, name="s.toml"):
    import tomli_w

    p = tmp_path / name
    p.write_bytes(tomli_w.dumps(data).encode())
    return p


def _mutate(path_keys, value):
    def f(d):
        t = d
        for k in path_keys[:-1]:
            t = t[k]
        if value is KeyError:
            del t[path_keys[-1]]
        else:
            t[path_keys[-1]] = value
    return f


BAD = [
    ("controller.alpha_v", _mutate(["controller", "alpha_v"], [[0.5, 0.5]]), "rows"),
    ("slaves.mass_kg", _mutate(["slaves", "mass_kg"], -0.5), "> 0"),
    ("controller.eps", _mutate(["controller", "eps"], 2.0), "< 2"),
    ("delay.forward.value_s", _mutate(["delay", "forward", "value_s"], -0.1), ">= 0"),
    ("controller.alpha_f", _mutate(["controller", "alpha_f"], [[0.9, 0.9], [0.9, 0.9]]), "per-port"),
    ("environment.stiffness_n_per_m", _mutate(["environment", "stiffness_n_per_m"], -1.0), ">= 0"),
    ("run.bogus_key", _mutate(["run", "bogus_key"], 1), "unknown key"),
    ("masters.count", _mutate(["masters", "count"], 0), ">= 1"),
    ("controller.mode", _mutate(["controller", "mode"], "magic"), "must be one of"),
    ("version", _mutate(["version"], 2), "must be 1"),
    ("run.duration_s", _mutate(["run", "duration_s"], 1e-5), "shorter than one control step"),
    # the spellings of before one vocabulary are refused, naming what replaced them
    ("controller.mode", _mutate(["controller", "mode"], "tdpc-switching"), 'use "switching"'),
    ("format", _mutate(["format"], 1), "use version = 1"),
    ("run.control_dt_s", _mutate(["run", "control_dt_s"], 0.001), "use run.dt_s"),
    ("controller.delay_rate_bound", _mutate(["controller", "delay_rate_bound"], 1.0), "use controller.eps"),
    ("channel", _mutate(["channel"], {"controller": "tdpc-switching"}), "use a [controller] table"),
    ("slaves.controller", _mutate(["slaves", "controller"], {"p_n_per_m": 370.0}), "controller.p_n_per_m"),
]


@pytest.mark.parametrize("key,mutate,rule", BAD, ids=[b[0] for b in BAD])
def test_bad_scenarios_exit_2_with_one_line(tmp_path, capsys, key, mutate, rule):
    data = copy.deepcopy(_data("table3_2_case1"))
    mutate(data)
    p = _write(tmp_path, data)
    rc = cli.main(["sim", str(p), "--out", str(tmp_path / "o"), "--no-figures", "--no-rrd"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert key in err and rule in err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_cli_rejects_bad_overrides_and_missing_file(tmp_path, capsys):
    assert cli.main(["sim", str(SCENARIOS / "table3_2_case1.toml"), "--out", str(tmp_path), "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert cli.main(["sim", str(SCENARIOS / "table3_2_case1.toml"), "--out", str(tmp_path), "--controller", "pid"]) == 2
    assert "--controller" in capsys.readouterr().err
    assert cli.main(["sim", str(SCENARIOS / "table3_2_case1.toml"), "--out", str(tmp_path), "--duration", "1e-4"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert cli.main(["sim", str(tmp_path / "nope.toml"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_thesis_2m3s_weights_refused_per_port_accepted_aggregate(tmp_path, capsys):
    data = _data("table3_4_case2")
    assert data["controller"]["weights_condition"] == "aggregate"
    strict = copy.deepcopy(data)
    strict["controller"]["weights_condition"] = "per-port"
    p = _write(tmp_path, strict)
    assert cli.main(["sim", str(p), "--out", str(tmp_path / "a"), "--duration", "0.2"]) == 2
    err = capsys.readouterr().err
    # slaves are numbered from 0: the thesis' slaves 2 and 3
    assert "controller.alpha_f" in err and "slave 1 gives 1.02" in err and "slave 2 gives 1.23" in err
    assert err.count("weights fail the per-port passivity condition") == 1  # said once
    rc = cli.main(["sim", str(CASE2), "--out", str(tmp_path / "b"), "--duration", "0.2", "--no-figures", "--no-rrd"])
    err = capsys.readouterr().err
    assert rc == 0 and "WARNING" in err and "aggregate" in err
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert s["weights"]["condition"] == "aggregate"
    assert s["weights"]["per_port_ok"] is False and s["weights"]["aggregate_ok"] is True
    assert s["weights"]["per_port_values"]["slaves"] == pytest.approx([0.75, 1.02, 1.23])


@pytest.mark.slow
def test_cli_writes_summary_figures_and_rrd(tmp_path):
    out = tmp_path / "run"
    rc = cli.main(["sim", str(CASE2), "--out", str(out), "--duration", "1.5", "--controller", "switching"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("controller", "duration_s", "steps", "wall_time_s", "realtime_factor", "channel_energy_min_j",
                "channel_energy_final_j", "nonfinite_values", "masters", "slaves", "weights"):
        assert key in s
    assert s["steps"] == 1500 and s["duration_s"] == 1.5 and s["controller"] == "switching"
    assert len(s["masters"]) == 2 and len(s["slaves"]) == 3
    for m in s["masters"]:
        assert set(m) >= {"position_final_m", "pc_active_fraction", "dissipated_energy_j"}
    for sl in s["slaves"]:
        assert set(sl) >= {"position_max_m", "position_final_m", "contact_force_peak_n", "pc_active_fraction",
                           "dissipated_energy_j", "tracking_rms_m"}
    assert set(s["weights"]) >= {"condition", "per_port_ok", "aggregate_ok", "per_port_values"}
    for name in ("positions.png", "forces.png", "observers.png", "contact.png", "energy.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from rerun.chunk import RrdReader

    chunks = list(RrdReader(str(out / "run.rrd")).stream().to_chunks())
    entities = {str(c.entity_path) for c in chunks}
    for e in ("/masters/0/x_m", "/masters/1/p_obs_m", "/slaves/2/f_e", "/slaves/0/diss_s", "/channel/energy_j"):
        assert e in entities
    rows = sum(c.num_rows for c in chunks if str(c.entity_path) == "/channel/energy_j")
    assert rows == 1500


# --- port identities and energy on random scenarios -------------------------------


def _identities(sc, res):
    s = res.signals
    eps = sc.eps
    for i, b in enumerate(sc.b_m):
        a = s["active_m"][i] > 0
        f_mc, v, f_pc, p = s["f_mc"][i][a], s["v_m"][i][a], s["f_pc"][i][a], s["p_obs_m"][i][a]
        rhs = (f_mc + b * v) ** 2 / (2 * b) - eps * f_mc ** 2 / (2 * b)
        np.testing.assert_allclose(p + v * f_pc, rhs, rtol=1e-9, atol=1e-12)
        assert np.all(s["p_obs_m"][i][~a] >= 0)
    for j, b in enumerate(sc.b_s):
        a = s["active_s"][j] > 0
        f_s, v_sc, v_pc, p = s["f_s"][j][a], s["v_sc"][j][a], s["v_pc"][j][a], s["p_obs_s"][j][a]
        rhs = (f_s - b * v_sc) ** 2 / (2 * b) - b * eps * v_sc ** 2 / 2
        np.testing.assert_allclose(p + v_pc * f_s, rhs, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(v_pc, f_s / b, rtol=1e-12, atol=0)


def _per_port_weights(draw, n_rows, n_cols):
    raw = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=n_rows * n_cols, max_size=n_rows * n_cols)))
    w = raw.reshape(n_rows, n_cols)
    scale = draw(st.floats(0.6, 1.0))
    # column c belongs to port c, and the condition counts the columns:
    # n_cols * sum_r w[r, c]^2 = scale <= 1 (tdpc.md, equal b)
    return (w / np.sqrt(n_cols * (w ** 2).sum(axis=0, keepdims=True)) * math.sqrt(scale)).tolist()


@st.composite
def scenarios(draw):
    n_m = draw(st.integers(1, 4))
    n_s = draw(st.integers(1, 4))
    sine = draw(st.booleans())
    if sine:
        amp = draw(st.floats(0.005, 0.05))
        fwd = {"kind": "sines", "offset_s": draw(st.floats(0.06, 0.3)), "terms": [[amp, draw(st.floats(1.0, 8.0))]]}
        bwd = {"kind": "sines", "offset_s": draw(st.floats(0.06, 0.3)), "terms": [[amp, draw(st.floats(1.0, 8.0))]]}
        eps = 1.0
    else:
        fwd = {"kind": "constant", "value_s": draw(st.sampled_from([0.0, 0.05, 0.1237, 0.3]))}
        bwd = {"kind": "constant", "value_s": draw(st.sampled_from([0.0, 0.02, 0.2]))}
        eps = draw(st.sampled_from([0.0, 0.5]))
    return {
        "version": 1,
        "run": {"duration_s": 1.5, "dt_s": 0.001, "plant_substeps": 10},
        "controller": {
            "mode": "switching", "b_ns_per_m": 2.5, "eps": eps,
            "alpha_v": _per_port_weights(draw, n_s, n_m),      # column i: master i
            "alpha_f": _per_port_weights(draw, n_m, n_s),      # column j: slave j
            "p_n_per_m": 370.0, "d_ns_per_m": 2.5,
        },
        "delay": {"forward": fwd, "backward": bwd},
        "masters": {"count": n_m, "mass_kg": draw(st.sampled_from([0.1, 0.3])),
                    "operator": {"stiffness_n_per_m": 75.0, "damping_ns_per_m": 50.0,
                                 "reference": {"kind": "sine", "amplitude_m": draw(st.floats(0.05, 1.0)),
                                               "omega_rad_per_s": draw(st.floats(0.5, 4.0))}}},
        "slaves": {"count": n_s, "mass_kg": draw(st.sampled_from([0.1, 0.5]))},
        "environment": {"kind": "wall", "position_m": draw(st.floats(0.0, 0.1)),
                        "stiffness_n_per_m": draw(st.sampled_from([3000.0, 30000.0])), "damping_ns_per_m": 0.0},
    }


@settings(max_examples=10, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(data=scenarios())
def test_random_scenarios_keep_energy_nonnegative_and_identities(data):
    sc = sim_tdpc.load_scenario(data)
    assert sc.weights.per_port_ok
    res = sim_tdpc.simulate(sc)
    e = res.signals["energy_j"]
    scale = 1e-9 * (1.0 + float(np.abs(res.signals["power_w"]).sum()) * sc.dt_s)
    assert e.min() >= -scale
    _identities(sc, res)


def test_identities_in_shipped_varying_delay_case():
    sc = sim_tdpc.load_scenario(_data("table3_4_case2"), overrides={"duration_s": 6.0})
    res = sim_tdpc.simulate(sc)
    assert res.signals["active_m"].any() and res.signals["active_s"].any()
    _identities(sc, res)


# --- closed forms ----------------------------------------------------------------


def _double(mass_kg, external, clock, x0=0.0):
    dev = PointMassDevice(mass_kg=mass_kg, external=external, substeps=10, initial_position_m=x0, clock=clock)
    dev.open()
    dev.activate()
    return dev


def test_wall_equilibrium_force_closed_form():
    # A slave PD holding x_cmd beyond a wall settles where K_p (x_cmd - x) = K_w (x - x_w):
    # f_e = K_p K_w (x_cmd - x_w) / (K_p + K_w).
    kp, kd, kw, x_w, d = 370.0, 2.5, 30000.0, 0.04, 0.01
    sp = tdpc.SlavePort(2.5, 0.0, "none", kp, kd)
    sp.reset(x_w + d)
    clock = FakeClock()
    wall = Wall(x_w, kw, 0.0)
    dev = _double(0.5, wall, clock, x0=x_w)
    for _ in range(20000):
        smp = dev.read()
        f = sp.step(0.0, float(smp.position_m[0]), float(smp.velocity_m_s[0]), 0.001)
        dev.command_force([f])
        clock.advance(0.001)
    x = float(dev.read().position_m[0])
    want = kp * kw * d / (kp + kw)
    assert wall.normal_force(x, 0.0) == pytest.approx(want, rel=1e-6)
    assert x == pytest.approx((kp * (x_w + d) + kw * x_w) / (kp + kw), abs=1e-9)
    assert f == pytest.approx(want, rel=1e-6)


def test_pd_step_response_without_delay():
    # m x'' + K_d x' + K_p x = K_p x_c: the underdamped step response.
    kp, kd, m, xc, dt = 370.0, 2.5, 0.5, 0.01, 0.001
    sp = tdpc.SlavePort(2.5, 0.0, "none", kp, kd)
    sp.reset(xc)
    clock = FakeClock()
    dev = _double(m, FreeSpace(), clock)
    wn = math.sqrt(kp / m)
    z = kd / (2 * math.sqrt(kp * m))
    wd = wn * math.sqrt(1 - z * z)
    xs = []
    for k in range(3000):
        smp = dev.read()
        x, v = float(smp.position_m[0]), float(smp.velocity_m_s[0])
        xs.append(x)
        dev.command_force([sp.step(0.0, x, v, dt)])
        clock.advance(dt)
    t = np.arange(3000) * dt
    closed = xc * (1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z * wn / wd * np.sin(wd * t)))
    xs = np.array(xs)
    # zero-order hold at 1 kHz lags half a period: error ~ x_c * wn * dt / 2
    assert np.abs(xs - closed).max() < 0.03 * xc
    overshoot = xs.max() / xc - 1
    assert overshoot == pytest.approx(math.exp(-math.pi * z / math.sqrt(1 - z * z)), rel=0.03)


def test_nonfinite_run_is_reported_not_hidden(tmp_path, capsys):
    # A finite but absurd wall (1e300 N/m) overflows the plant's forces and the
    # observers' products: the run says so (summary, stderr, exit code 1).
    data = _data("table3_4_case1")
    data["environment"]["stiffness_n_per_m"] = 1e300
    p = _write(tmp_path, data)
    rc = cli.main(["sim", str(p), "--out", str(tmp_path / "o"), "--duration", "1.0", "--no-rrd"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "non-finite values" in err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["nonfinite_values"] > 0 and 0 < s["first_nonfinite_s"] < 1.0
    assert (tmp_path / "o" / "energy.png").exists()


def test_trace_delay_file_next_to_the_scenario(tmp_path):
    t = np.arange(0, 3.01, 0.01)
    (tmp_path / "delay.csv").write_text("t_s,delay_s\n" + "".join(f"{a:.3f},{0.1 + 0.05 * math.sin(3 * a):.6f}\n"
                                                                  for a in t))
    data = copy.deepcopy(_data("table3_4_case1"))
    data["delay"]["forward"] = {"kind": "trace", "file": "delay.csv"}
    p = _write(tmp_path, data)
    rc = cli.main(["sim", str(p), "--out", str(tmp_path / "o"), "--duration", "2.0", "--no-figures", "--no-rrd"])
    assert rc == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["delay"]["forward"]["kind"] == "trace" and s["delay"]["forward"]["rows"] == len(t)
    assert s["channel_energy_min_j"] >= -1e-9
    # a trace whose rate exceeds eps is refused for the switching controller
    (tmp_path / "delay.csv").write_text("0,0.1\n0.1,0.4\n")
    assert cli.main(["sim", str(p), "--out", str(tmp_path / "o2"), "--duration", "0.5"]) == 2


def test_out_dir_that_cannot_be_created_is_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = cli.main(["sim", str(SCENARIOS / "table3_2_case1.toml"), "--out", str(blocker / "sub"), "--duration", "0.1"])
    assert rc == 2 and "--out" in capsys.readouterr().err


# --- recording and outputs --------------------------------------------------------


@pytest.mark.parametrize("controller", ["switching", "conventional", "none"])
def test_the_signals_are_the_two_sites_records(controller):
    """simulate() reads every signal from the two sites' records (one row per step, one
    fake clock) and derives the rest by their definitions: f_m = f_mc + f_pc, the
    dissipations and the channel energy are the running sums of their powers, the
    tracking reference is the master position the slave's sample in use was sent from."""
    sc = sim_tdpc.load_scenario(_data("table3_4_case2"), overrides={"duration_s": 1.2, "controller": controller})
    res = sim_tdpc.simulate(sc)
    s, dt = res.signals, sc.dt_s
    (dm, cm), (ds, cs) = res.records["master"], res.records["slave"]
    assert dm.shape[0] == ds.shape[0] == sc.steps
    np.testing.assert_array_equal(dm[:, cm["t_ns"]], ds[:, cs["t_ns"]])          # aligned rows
    for i in range(sc.n_m):
        np.testing.assert_array_equal(s["x_m"][i], dm[:, cm[f"pos_m[{i}]"]])
        np.testing.assert_array_equal(s["f_mc"][i], dm[:, cm[f"f_mc_n[{i}]"]])
        ok = np.isfinite(s["f_m"][i])
        np.testing.assert_allclose(s["f_m"][i][ok], (s["f_mc"][i] + s["f_pc"][i])[ok], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(s["diss_m"][i], np.cumsum(s["v_m"][i] * s["f_pc"][i]) * dt, rtol=1e-9, atol=1e-12)
    for j in range(sc.n_s):
        np.testing.assert_array_equal(s["x_s"][j], ds[:, cs[f"pos_m[{j}]"]])
        np.testing.assert_allclose(s["diss_s"][j], np.cumsum(s["v_pc"][j] * s["f_s"][j]) * dt, rtol=1e-9, atol=1e-12)
        # the contact force the slave's sensor read is the wall's on the recorded motion
        wall = Wall(0.04, 30000.0, 0.0)
        want = [wall.normal_force(x, v) for x, v in zip(s["x_s"][j], s["v_s"][j])]
        np.testing.assert_allclose(s["f_e"][j], want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s["energy_j"], np.cumsum(s["power_w"]) * dt, rtol=1e-9, atol=1e-12)
    # the slaves' reference: the master positions of the sample in use. The master's sample j
    # is received at its send time and released T(t_j) later (whole ns), at a step, one at the soonest
    j = np.arange(sc.steps)
    period_ns = round(dt * 1e9)
    emul_ns = (sc.delay_fwd.values(j * dt) * 1e9).astype(np.int64)
    release = np.maximum(j + 1, j + -(-emul_ns // period_ns))
    in_use = np.searchsorted(release, j, side="right") - 1          # the newest released by step k
    k = np.flatnonzero(in_use >= 0)
    np.testing.assert_array_equal(s["x_ref_s"][:, k], sc.alpha_v @ s["x_m"][:, in_use[k]])
    if controller == "none":
        assert not s["active_m"].any() and not s["active_s"].any()
    else:
        assert s["active_m"].any() and s["active_s"].any()


def test_decimate_minmax_keeps_extremes_order_and_short_series():
    rng = np.random.default_rng(3)
    t = np.arange(20001) * 0.001
    y = np.sin(t) + 0.01 * rng.normal(size=t.size)
    y[7777] = 5.0            # a one-sample spike a stride would miss
    y[12345] = -4.0
    td, yd = sim_tdpc.decimate_minmax(t, y, 5000)
    assert len(td) <= 5002 and len(td) == len(yd)
    assert np.all(np.diff(td) > 0)                          # time order, no duplicates
    assert yd.max() == 5.0 and yd.min() == -4.0
    assert td[0] == t[0] and td[-1] == t[-1]
    idx = np.searchsorted(t, td)
    np.testing.assert_array_equal(y[idx], yd)              # only real samples, unchanged
    # every bucket's extremes survive: the decimated envelope bounds the series per window
    per = -(-len(y) // 2500)
    for b in range(0, len(y), per * 97):
        seg = y[b:b + per]
        inside = yd[(td >= t[b]) & (td <= t[min(b + per, len(t)) - 1])]
        assert inside.max() == seg.max() and inside.min() == seg.min()
    ts, ys = sim_tdpc.decimate_minmax(t[:100], y[:100], 5000)
    assert ts is t[:100].base or np.array_equal(ts, t[:100])
    np.testing.assert_array_equal(ys, y[:100])


def test_summary_says_which_time_each_realtime_factor_counts(tmp_path):
    s = sim_tdpc.run_scenario(_data("table3_4_case2"), out_dir=tmp_path,
                              overrides={"duration_s": 0.5, "figures": False, "rrd": False})
    assert "loop only" in s["realtime_factor_basis"]
    assert s["realtime_factor"] == pytest.approx(0.5 / s["wall_time_s"])
    assert s["realtime_factor_total"] == pytest.approx(0.5 / s["total_wall_time_s"])
    assert s["total_wall_time_s"] > s["wall_time_s"] > 0       # the whole run contains the loop
    assert s["realtime_factor_total"] < s["realtime_factor"]
    assert json.loads((tmp_path / "summary.json").read_text())["realtime_factor_total"] == s["realtime_factor_total"]


def test_run_too_long_for_memory_is_refused_by_name(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sim_tdpc, "_available_memory_bytes", lambda: 10_000_000)    # 10 MB "available"
    rc = cli.main(["sim", str(CASE2), "--out", str(tmp_path / "o"), "--duration", "20", "--no-figures", "--no-rrd"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert "run.duration_s" in err[-1] and "GiB" in err[-1] and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "o" / "summary.json").exists()
    monkeypatch.setattr(sim_tdpc, "_available_memory_bytes", lambda: 100_000_000)   # enough for 2 s
    assert cli.main(["sim", str(CASE2), "--out", str(tmp_path / "o"), "--duration", "2", "--no-figures",
                     "--no-rrd"]) == 0
