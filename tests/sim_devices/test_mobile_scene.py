"""The team's 3-D rerun scene: batched frames, static parts once, non-finite frames left out."""

from __future__ import annotations

import numpy as np

from hapbridge.sim_devices.mobile import scene

from ..rrd_contents import chunks, temporal_rows


def _frames(k: int, n: int, rng):
    q = rng.normal(size=(k, n, 5))
    ee = rng.normal(size=(k, n, 3))
    return dict(q=q, ee_m=ee, object_pose=rng.normal(size=(k, 4)), grasp_force_n=rng.normal(size=(k, n, 3)),
                f_e_n=rng.normal(size=(k, 2)))


def test_frames_are_batched_and_a_nonfinite_frame_is_a_gap(tmp_path):
    import rerun as rr

    rng = np.random.default_rng(3)
    k, n = 6, 3
    f = _frames(k, n, rng)
    f["q"][2, 1, 0] = np.nan          # frame 2: no base, no arm; the object still drawn
    f["f_e_n"][4, 0] = np.inf         # frame 4: no environment arrow
    rec = rr.RecordingStream("test-scene")
    rec.save(str(tmp_path / "s.rrd"))
    scene.log_static(rec, "/slave/world", n)
    scene.send_frames(rec, "/slave/world", np.arange(k) * 0.04, task_axes=("x", "z"), link1_length_m=0.5, **f)
    rec.flush()
    rec.disconnect()
    rows = temporal_rows(tmp_path / "s.rrd")
    assert rows == {"/slave/world/bases": k - 1, "/slave/world/arms": k - 1, "/slave/world/object": k,
                    "/slave/world/object/centre": k, "/slave/world/grasp_forces": k,
                    "/slave/world/environment_force": k - 1}
    static = {str(c.entity_path) for c in chunks(tmp_path / "s.rrd") if c.is_static}
    assert {"/slave/world/bases", "/slave/world/arms", "/slave/world/object"} <= static
    # the arrow on the task axes x, z: -F_e scaled, nothing on y
    for c in chunks(tmp_path / "s.rrd"):
        if str(c.entity_path) == "/slave/world/environment_force" and not c.is_static:
            vec = np.array(c.to_record_batch().column("Arrows3D:vectors").to_pylist()[0][0])
            np.testing.assert_allclose(vec, -scene.ENVIRONMENT_FORCE_M_PER_N * np.array(
                [f["f_e_n"][0, 0], 0.0, f["f_e_n"][0, 1]]), rtol=1e-6)
