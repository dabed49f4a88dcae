"""shared.small gives numpy's own answers, bit for bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared import small

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
FINITE = st.floats(-1e150, 1e150, allow_nan=False, width=64)
SHAPES = st.sampled_from([(3,), (4,), (3, 3), (0,), (7,)])


@settings(max_examples=500, deadline=None)
@given(arrays(np.float64, SHAPES, elements=FLOATS))
def test_all_finite_is_numpys(v) -> None:
    assert small.all_finite(v) == bool(np.all(np.isfinite(v)))


@settings(max_examples=500, deadline=None)
@given(arrays(np.float64, st.sampled_from([(3,), (4,)]), elements=FINITE))
def test_norm_is_numpys_bit_for_bit(v) -> None:
    assert small.norm(v) == float(np.linalg.norm(v))


@settings(max_examples=500, deadline=None)
@given(arrays(np.float64, (3,), elements=FLOATS), FINITE, FINITE, arrays(np.float64, (3,), elements=FINITE))
def test_clip_is_numpys_bit_for_bit(v, a, b, bounds) -> None:
    lo, hi = min(a, b), max(a, b)
    np.testing.assert_array_equal(small.clip(v, lo, hi), np.clip(v, lo, hi))
    lo_v, hi_v = np.minimum(bounds, hi), np.maximum(bounds, hi)
    np.testing.assert_array_equal(small.clip(v, lo_v, hi_v), np.clip(v, lo_v, hi_v))
