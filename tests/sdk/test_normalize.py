"""Tests of transnet_infer.pipeline.normalize against float64 references written from ARCHITECTURE.md."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from transnet_infer.errors import InputError
from transnet_infer.pipeline.normalize import denormalize_depth, normalize_depth, normalize_rgb, valid_depth

MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]

# Raw depth values: in range, out of range, holes and garbage.
raw_values = st.one_of(
    st.floats(0.0, 5.0, width=32),
    st.sampled_from([0.0, -1.0, np.nan, np.inf, -np.inf, 1e-4, 100.0]),
)
constants = st.fixed_dictionaries(
    {
        "range_min": st.floats(0.05, 0.5),
        "range_max": st.floats(1.0, 4.0),
        "margin": st.floats(0.01, 0.5),
        "min_span": st.floats(0.01, 1.0),
    }
)


def reference(d: np.ndarray, range_min, range_max, margin, min_span):
    """Float64 normalisation of one patch, step by step as documented; None without valid depth."""
    d = d.astype(np.float64)
    ok = np.zeros(d.shape, dtype=bool)
    for idx in np.ndindex(d.shape):
        x = d[idx]
        ok[idx] = bool(np.isfinite(x) and x > 0 and range_min <= x <= range_max)
    if not ok.any():
        return None
    lo, hi = d[ok].min(), d[ok].max()
    span = max(hi - lo, min_span)
    lo_p, hi_p = lo - margin * span, hi + margin * span
    out = np.zeros(d.shape)
    out[ok] = (d[ok] - lo_p) / (hi_p - lo_p)
    return out, ok, lo_p, hi_p


@settings(deadline=None, derandomize=True, max_examples=200)
@given(arrays(np.float32, (6, 7), elements=raw_values), constants)
def test_valid_depths_land_in_the_documented_interval_and_holes_stay_zero(d, c):
    ref = reference(d, **c)
    if ref is None:
        with pytest.raises(InputError) as info:
            normalize_depth(d, **c)
        assert info.value.argument == "depth"
        return
    expected, ok, lo_p, hi_p = ref
    out, lo, hi = normalize_depth(d, **c)
    assert out.dtype == np.float32 and out.shape == d.shape
    np.testing.assert_array_equal(valid_depth(d, c["range_min"], c["range_max"]), ok)
    assert np.all(out[~ok] == 0.0)
    m = c["margin"]
    bound = m / (1 + 2 * m)
    assert np.all(out[ok] >= bound - 1e-6) and np.all(out[ok] <= 1 - bound + 1e-6)
    assert np.all(out[ok] > 0)
    np.testing.assert_allclose(out, expected, atol=1e-6)
    np.testing.assert_allclose((lo, hi), (lo_p, hi_p), rtol=1e-12)
    assert isinstance(lo, float) and isinstance(hi, float)
    # Undoing it gives the raw valid depths back (to float32 precision of the normalised value).
    back = denormalize_depth(out, lo, hi)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back[ok], d[ok].astype(np.float64), rtol=0, atol=2e-7 * (hi_p - lo_p) + 1e-6)


def test_extremes_map_onto_the_interval_ends_when_the_span_is_wide():
    d = np.array([[0.0, 0.8], [1.4, np.nan]], dtype=np.float32)
    out, lo, hi = normalize_depth(d, range_min=0.1, range_max=3.0, margin=0.1, min_span=0.2)
    span = np.float64(np.float32(1.4)) - np.float64(np.float32(0.8))
    np.testing.assert_allclose((lo, hi), (0.8 - 0.1 * span, 1.4 + 0.1 * span), rtol=1e-6)
    np.testing.assert_allclose(out, [[0.0, 0.1 / 1.2], [1 - 0.1 / 1.2, 0.0]], atol=1e-7)


def test_a_flat_patch_uses_min_span():
    d = np.full((3, 3), 1.0, dtype=np.float32)
    out, lo, hi = normalize_depth(d, range_min=0.1, range_max=3.0, margin=0.1, min_span=0.2)
    np.testing.assert_allclose((lo, hi), (1.0 - 0.02, 1.0 + 0.02), rtol=1e-12)
    np.testing.assert_allclose(out, 0.5, atol=1e-7)


def test_range_filter_removes_out_of_range_values():
    d = np.array([[0.05, 0.5, 3.5, -0.7], [np.inf, 1.0, 0.0, np.nan]], dtype=np.float32)
    out, lo, hi = normalize_depth(d, range_min=0.1, range_max=3.0, margin=0.1, min_span=0.2)
    np.testing.assert_array_equal(out != 0, [[False, True, False, False], [False, True, False, False]])
    np.testing.assert_allclose((lo, hi), (0.5 - 0.05, 1.0 + 0.05), rtol=1e-12)


@settings(deadline=None, derandomize=True, max_examples=50)
@given(arrays(np.float32, (4, 5, 6), elements=raw_values), constants, st.floats(0.5, 2.0))
def test_a_batch_equals_its_patches_one_by_one(d, c, fallback):
    out, lo, hi = normalize_depth(d, **c, fallback=fallback)
    assert out.shape == d.shape and lo.shape == hi.shape == (4,)
    for b in range(4):
        ref = reference(d[b], **c)
        if ref is None:
            # No valid depth: lo = hi = fallback, the span is min_span.
            expected_lo = fallback - c["margin"] * c["min_span"]
            np.testing.assert_allclose((lo[b], hi[b]), (expected_lo, fallback + c["margin"] * c["min_span"]))
            assert np.all(out[b] == 0)
        else:
            np.testing.assert_allclose(out[b], ref[0], atol=1e-6)
            np.testing.assert_allclose((lo[b], hi[b]), ref[2:], rtol=1e-12)
    back = denormalize_depth(out[:, None], lo, hi)  # the graph's (B, 1, P, P) layout
    expected = lo[:, None, None] + out.astype(np.float64) * (hi - lo)[:, None, None]
    np.testing.assert_allclose(back[:, 0], expected, rtol=1e-6)


def test_no_valid_depth_without_fallback_names_the_patches():
    d = np.ones((3, 4, 4), dtype=np.float32)
    d[1] = 0.0
    with pytest.raises(InputError, match=r"patches \[1\]"):
        normalize_depth(d, 0.1, 3.0, 0.1, 0.2)
    _, lo, _ = normalize_depth(d, 0.1, 3.0, 0.1, 0.2, fallback=[5.0, 2.0, 5.0])
    np.testing.assert_allclose(lo[1], 2.0 - 0.02)


def test_a_zero_margin_is_refused():
    # The manifest allows margin = 0 (docs/SPEC.md §6.2); the other constants are checked there.
    with pytest.raises(InputError) as info:
        normalize_depth(np.ones((2, 2), np.float32), range_min=0.1, range_max=3.0, margin=0.0, min_span=0.2)
    assert info.value.argument == "depth_norm"


def test_denormalize_a_single_patch():
    np.testing.assert_allclose(denormalize_depth(np.full((2, 2), 0.25), 1.0, 3.0), 1.5)


@settings(deadline=None, derandomize=True, max_examples=30)
@given(arrays(np.uint8, (2, 5, 4, 3)))
def test_normalize_rgb_matches_a_float64_reference(x):
    out = normalize_rgb(x, MEAN, STD)
    assert out.dtype == np.float32 and out.shape == (2, 3, 5, 4)
    for c in range(3):
        ref = (x[..., c].astype(np.float64) / 255.0 - MEAN[c]) / STD[c]
        np.testing.assert_allclose(out[:, c], ref, atol=1e-6)
    np.testing.assert_array_equal(normalize_rgb(x[1], MEAN, STD), out[1:2])
