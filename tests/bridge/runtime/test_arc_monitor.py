"""Live rerun of the ARC channel: the layouts and blueprints of both halves, an ARC pair's
run.rrd (every declared series, the 3-D scene at ~25 Hz, the blueprint), masked values as gaps."""

from __future__ import annotations

import numpy as np
import pytest

from hapbridge.analysis.records import load_records
from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime import rerun_layout
from hapbridge.bridge.runtime.monitor import Monitor
from hapbridge.bridge.runtime.rerun_sink import RerunSink

from ...rrd_contents import blueprint_view_names, entity_paths, scalars, temporal_rows
from .harness import delayed_pair

MS = 1_000_000
STEPS = 600




def _views(item) -> list:
    """Every view of a blueprint, depth first."""
    if hasattr(item, "root_container"):
        return _views(item.root_container)
    if hasattr(item, "origin"):
        return [item]
    return [v for child in item.contents for v in _views(child)]


def _declared(layout) -> set[str]:
    return {s.entity for s in layout.series} | {c.entity for c in layout.constants}


@pytest.fixture(scope="module")
def arc_run(tmp_path_factory):
    """An ARC pair on the fake clock, each site with its monitor saving run.rrd."""
    p = delayed_pair("arc", take_records=False)
    mons = {}
    for site in (p.master, p.slave):
        out = tmp_path_factory.mktemp(site.role)
        mons[site.role] = mon = Monitor(site, MonitorConfig(rerun="save", batch_ms=50.0), out, meta=site.meta())
        assert mon.open() == [] and mon.sink is not None
    for _ in range(STEPS // 200):
        p.step(200)
        for mon in mons.values():
            mon.drain()
    for site in (p.master, p.slave):
        site.recorder.flush_partial()
        mons[site.role].finish()
        assert mons[site.role].errors == 0 and site.recorder.dropped_rows == 0
    return p, {role: mon.out_dir for role, mon in mons.items()}


def _check_layout(site, other, channel: str) -> None:
    """The blueprint builds with a tab per site, the same from both sites, and each of its
    views shows series the layout of the site it belongs to sends."""
    import rerun.blueprint as rrb

    layout = rerun_layout.for_site(site)
    assert layout.role == site.role
    bp = layout.blueprint()
    assert isinstance(bp.root_container, rrb.Tabs)
    assert [t.name for t in bp.root_container.contents] == ["master site", "slave site"]
    assert {v.name for v in _views(bp)} == {v.name for v in _views(rerun_layout.for_site(other).blueprint())}
    for tab in bp.root_container.contents:
        role = tab.name.split()[0]
        owner = site if role == site.role else other
        views = _views(tab)
        assert len(views) >= 6
        sent = _declared(rerun_layout.for_site(owner))
        scene_root = getattr(rerun_layout.for_site(owner).scene, "root", None)
        for v in views:
            assert v.origin.startswith(f"/{role}/"), v.origin
            if isinstance(v.contents, list):
                assert set(v.contents) <= sent, (v.name, sorted(set(v.contents) - sent))
            elif v.origin != scene_root and not v.origin.endswith("/events"):
                assert any(e.startswith(v.origin + "/") for e in sent), (v.name, v.origin)
        if owner is site and channel == "arc":  # each series ARC sends is in a view (TDPC also sends ports' flags unshown)
            shown = {e for v in views if isinstance(v.contents, list) for e in v.contents}
            below = [v.origin + "/" for v in views if not isinstance(v.contents, list)]
            assert not {e for e in sent if e not in shown and not any(e.startswith(b) for b in below)}
    assert (layout.scene is not None) == (channel == "arc" and site.role == "slave")


def test_the_arc_blueprints_build_and_show_what_their_layouts_send(arc_run):
    p, _ = arc_run
    _check_layout(p.master, p.slave, "arc")
    _check_layout(p.slave, p.master, "arc")


def test_the_tdpc_blueprints_build_and_show_what_their_layouts_send():
    p = delayed_pair("tdpc")
    _check_layout(p.master, p.slave, "tdpc")
    _check_layout(p.slave, p.master, "tdpc")


def test_an_arc_pair_records_the_series_the_scene_and_the_blueprint(arc_run):
    p, out = arc_run
    for site in (p.master, p.slave):
        rrd = out[site.role] / "run.rrd"
        got = entity_paths(rrd)
        assert _declared(rerun_layout.for_site(site)) <= got, sorted(_declared(rerun_layout.for_site(site)) - got)
    master, slave = entity_paths(out["master"] / "run.rrd"), entity_paths(out["slave"] / "run.rrd")
    for want in ("/master/position/x_md0_m", "/master/position/x_m1_m", "/master/operator/f_h0_n",
                 "/master/force/f_hat0_n", "/master/force/f_env1_n", "/master/force/f_recv0_n",
                 "/master/theta_e/theta_K_e1_n_per_m", "/master/model/theta_m0", "/master/safety/remote_gain",
                 "/master/delay/total_ms", "/master/loop/late_us"):
        assert want in master, want
    for want in ("/slave/world/bases", "/slave/world/arms", "/slave/world/object", "/slave/world/object/centre",
                 "/slave/world/grasp_forces", "/slave/world/environment_force", "/slave/force/f_e0_n",
                 "/slave/theta_e/theta_B_e1_ns_per_m", "/slave/theta_e/true/theta_B_e1_ns_per_m",
                 "/slave/object/x_o0_m", "/slave/object/x_od1_m", "/slave/object/k_m_x_in0_m",
                 "/slave/estimator/estimator_state", "/slave/estimator/gamma_max", "/slave/law/tau_max_nm",
                 "/slave/safety/plant_gain", "/slave/delay/total_ms", "/slave/loop/late_us"):
        assert want in slave, want
    assert not any(e.startswith("/slave/channel") or e.startswith("/master/channel") for e in master | slave)
    # the scene: about 25 frames per second of run, every entity of it in every frame
    rows = temporal_rows(out["slave"] / "run.rrd")
    frames = {rows[e] for e in rows if e.startswith("/slave/world/")}
    assert len(frames) == 1 and abs(frames.pop() - 25 * STEPS * 1e-3) <= 1
    # each file holds its site's blueprint
    for site in (p.master, p.slave):
        names = blueprint_view_names(out[site.role] / "run.rrd")
        assert names == {v.name for v in _views(rerun_layout.for_site(site).blueprint())}, names
    assert "team, object, grasp and environment forces" in blueprint_view_names(out["slave"] / "run.rrd")
    # the truth line is the simulated theta_e
    t, v = scalars(out["slave"] / "run.rrd", "/slave/theta_e/true/theta_K_e0_n_per_m")
    assert t.size and np.all(v == p.slave.half.meta["theta_e_true"][2])


def test_nan_and_masked_steps_are_gaps_never_zeros(arc_run):
    p, out = arc_run
    # the internal force is recorded every 10th step (NaN between): exactly those steps are sent
    d, col, meta = load_records(out["slave"])
    t_rec = (d[:, col["t_ns"]] - d[0, col["t_ns"]]) * 1e-9
    f = d[:, col["internal_force_n"]]
    t, v = scalars(out["slave"] / "run.rrd", "/slave/grasp/internal_force_n")
    keep = np.isfinite(f)
    assert keep.sum() == pytest.approx(d.shape[0] / 10, abs=1)
    np.testing.assert_allclose(t, t_rec[keep], atol=1e-9)
    np.testing.assert_array_equal(v, f[keep])
    # what the master received: nothing before the first remote sample (not its starting zeros)
    d, col, _ = load_records(out["master"])
    t_rec = (d[:, col["t_ns"]] - d[0, col["t_ns"]]) * 1e-9
    first = np.flatnonzero(np.isfinite(d[:, col["remote_age_ms"]]))[0]
    assert first > 0
    t, v = scalars(out["master"] / "run.rrd", "/master/theta_e/theta_K_e0_n_per_m")
    assert t[0] == pytest.approx(t_rec[first], abs=1e-9) and t.size == d.shape[0] - first
    assert np.all(v != 0.0)


def test_the_operator_force_is_sent_only_where_its_sensor_flag_is_valid(arc_run, tmp_path):
    """The monitor fed with a records chunk whose force sensor went missing for 100 steps
    (the device keeps its last force: it must not reach the plot)."""
    p, out = arc_run
    site = p.master
    d, col, _ = load_records(out["master"])
    chunk = d[:500].copy()
    chunk[200:300, col["fsens"]] = -1.0
    sink = RerunSink(MonitorConfig(rerun="save"), rerun_layout.for_site(site), site.columns, tmp_path / "run.rrd")
    sink.t0_ns = float(chunk[0, col["t_ns"]])
    sink.log_chunk(chunk)
    sink.close()
    t, v = scalars(tmp_path / "run.rrd", "/master/operator/f_h0_n")
    t_rec = (chunk[:, col["t_ns"]] - chunk[0, col["t_ns"]]) * 1e-9
    valid = np.r_[0:200, 300:500]
    np.testing.assert_allclose(t, t_rec[valid], atol=1e-9)
    np.testing.assert_array_equal(v, chunk[valid, col["f_h0_n"]])
    t_pos, _ = scalars(tmp_path / "run.rrd", "/master/position/x_m0_m")   # the others are not masked
    assert t_pos.size == 500


@pytest.mark.slow
def test_two_arc_daemons_write_their_rrd_with_every_series(tmp_path):
    """The daemon path (two processes, TCP): the monitor opens each half's layout."""
    import json
    import time

    from hapbridge.bridge import launch

    m_cfg, s_cfg = launch.site_configs(tmp_path, link="tcp", delay_ms=20.0, channel="arc", rerun="save",
                                       watchdog_ms=1000.0)
    sites = {role: launch.SiteProcess(cfg, tmp_path / role, launch.control_socket_of(cfg))
             for role, cfg in (("master", m_cfg), ("slave", s_cfg))}
    try:
        connected = launch.wait_connected(list(sites.values()), 60.0)
        if connected:
            time.sleep(1.5)
    finally:
        for s in sites.values():
            s.stop()
        codes = {role: s.wait(30.0) for role, s in sites.items()}
    logs = "\n".join(s.log_text() for s in sites.values())
    assert connected and codes == {"master": 0, "slave": 0}, logs
    p = delayed_pair("arc")
    for site in (p.master, p.slave):
        st = json.loads((tmp_path / site.role / "stats.json").read_text())
        assert not any("rerun" in w for w in st["warnings"]), st["warnings"]
        got = entity_paths(tmp_path / site.role / "run.rrd")
        assert _declared(rerun_layout.for_site(site)) <= got, sorted(_declared(rerun_layout.for_site(site)) - got)
    rows = temporal_rows(tmp_path / "slave" / "run.rrd")
    assert rows["/slave/world/bases"] >= 25


def test_the_scene_is_on_the_series_timelines(arc_run):
    """The 3-D scene's frames are on ``t``, ``step`` and ``time`` like every series, so the
    viewer shows them whichever timeline is selected."""
    import warnings

    import rerun.chunk

    _, out = arc_run
    warnings.simplefilter("ignore")  # a streamed .rrd has no footer
    chunks = [c for c in rerun.chunk.RrdReader(str(out["slave"] / "run.rrd")).stream().to_chunks()
              if not c.is_static and str(c.entity_path).startswith("/slave/world/")]
    assert chunks
    for c in chunks:
        assert {"t", "step", "time"} <= set(c.timeline_names), (c.entity_path, c.timeline_names)

