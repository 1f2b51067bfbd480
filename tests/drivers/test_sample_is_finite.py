"""Sample.is_finite (on every device's 1 kHz path) agrees with numpy's element-wise check."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hapbridge.drivers.base import Sample

VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 0.0]))


@settings(max_examples=300, deadline=None)
@given(pos=arrays(float, st.integers(0, 3), elements=VALUES), vel=arrays(float, st.integers(0, 3), elements=VALUES),
       force=st.one_of(st.none(), arrays(float, 3, elements=VALUES)),
       gimbal=st.one_of(st.none(), arrays(float, 3, elements=VALUES)))
def test_is_finite_matches_numpy(pos, vel, force, gimbal):
    s = Sample(0, 0, pos, vel, force, gimbal_rad=gimbal)
    expected = all(np.isfinite(a).all() for a in (pos, vel, force, gimbal) if a is not None)
    assert s.is_finite() == expected
