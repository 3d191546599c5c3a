"""Tests of transnet_infer.pipeline.normalize against float64 references written from ARCHITECTURE.md."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from transnet_infer.errors import InputError
from transnet_infer.pipeline.normalize import (
    denormalize_depth,
    float32_range,
    normalize_depth,
    normalize_rgb,
    rgb_table,
    valid_depth,
)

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


# ---- The fast paths against the formulas they replace, bit for bit ----------------------------
# References written the straightforward way: the float32 formula over every pixel for RGB, the
# range filter and the normalisation in float64 for depth (what this module computed before its
# lookup table, float32 bounds and masked copy).


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint8)


def rgb_formula(x: np.ndarray, mean, std) -> np.ndarray:
    """``(rgb / 255 - mean) / std`` in float32 on every pixel, laid out (B, 3, P, P)."""
    y = (x.astype(np.float32) / np.float32(255.0) - np.float32(mean)) / np.float32(std)
    return y.transpose(0, 3, 1, 2)


def valid64(d, range_min, range_max) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return np.isfinite(d) & (d > 0) & (d >= range_min) & (d <= range_max)


def normalize64(d, range_min, range_max, margin, min_span, fallback):
    """normalize_depth in float64 throughout, written plainly (B, P, P) -> (float32 out, lo', hi')."""
    d = np.asarray(d, dtype=np.float64)
    ok = valid64(d, range_min, range_max)
    lo = np.where(ok, d, np.inf).reshape(len(d), -1).min(axis=1)
    hi = np.where(ok, d, -np.inf).reshape(len(d), -1).max(axis=1)
    empty = ~ok.reshape(len(d), -1).any(axis=1)
    lo, hi = np.where(empty, fallback, lo), np.where(empty, fallback, hi)
    span = np.maximum(hi - lo, min_span)
    lo_p, hi_p = lo - margin * span, hi + margin * span
    scale = 1.0 / (hi_p - lo_p)
    out = np.where(ok, (d - lo_p[:, None, None]) * scale[:, None, None], 0.0).astype(np.float32)
    return out, lo_p, hi_p


def test_the_rgb_table_is_the_float32_formula_and_close_to_float64():
    table = rgb_table(MEAN, STD)
    assert table.shape == (3, 256) and table.dtype == np.float32
    v = np.arange(256, dtype=np.uint8).reshape(1, 16, 16, 1).repeat(3, axis=3)
    np.testing.assert_array_equal(_bits(table.reshape(3, 16, 16)), _bits(rgb_formula(v, MEAN, STD)[0]))
    exact = (np.arange(256)[None, :] / 255.0 - np.array(MEAN)[:, None]) / np.array(STD)[:, None]
    # Three float32 roundings of values below 3 in magnitude: within a few float32 ulps.
    np.testing.assert_allclose(table, exact, rtol=0, atol=4 * np.finfo(np.float32).eps * 3)


@settings(deadline=None, derandomize=True, max_examples=40)
@given(arrays(np.uint8, st.tuples(st.integers(1, 4), st.integers(1, 9), st.integers(1, 9), st.just(3))),
       st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.lists(st.floats(0.01, 2.0), min_size=3, max_size=3))
def test_normalize_rgb_is_the_float32_formula_bit_for_bit(x, mean, std):
    out = normalize_rgb(x, mean, std)
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_array_equal(_bits(out), _bits(rgb_formula(x, mean, std)))


def test_normalize_rgb_takes_views_and_refuses_other_dtypes():
    x = np.random.default_rng(4).integers(0, 256, (3, 12, 10, 3), dtype=np.uint8)
    view = x[:, ::2, 1:, :]  # not contiguous
    np.testing.assert_array_equal(_bits(normalize_rgb(view, MEAN, STD)), _bits(rgb_formula(view, MEAN, STD)))
    assert normalize_rgb(np.zeros((0, 4, 4, 3), np.uint8), MEAN, STD).shape == (0, 3, 4, 4)
    with pytest.raises(InputError) as info:
        normalize_rgb(x.astype(np.float32), MEAN, STD)
    assert info.value.argument == "rgb"


# Bounds: float32 values, their neighbours, values between two float32s, and the range's ends.
def _around(x: float) -> list[float]:
    with np.errstate(over="ignore"):
        f = np.float32(x)
        return [float(f), float(np.nextafter(f, np.float32(0))), float(np.nextafter(f, np.float32(np.inf))), x]


bounds = st.one_of(
    st.floats(0.0, 10.0),
    st.sampled_from([0.0, 5e-324, 1e-45, 1e-40, 0.1, 0.3, 3.0, 1e38, 3.4028234663852886e38, 3.5e38, 1e300]),
).flatmap(lambda x: st.sampled_from(_around(x)))
depth32 = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-45, np.float32(0.1), np.float32(3.0), 3.4028235e38]),
)


@settings(deadline=None, derandomize=True, max_examples=300)
@given(arrays(np.float32, (5, 7), elements=depth32), bounds, bounds)
def test_float32_bounds_select_exactly_what_float64_does(d, a, b):
    range_min, range_max = min(a, b), max(a, b)
    # The bounds themselves as depths: the filter is inclusive at both ends.
    with np.errstate(over="ignore"):
        d.flat[:2] = np.float32([range_min, range_max])
    lo, hi = float32_range(range_min, range_max)
    assert lo.dtype == hi.dtype == np.float32
    np.testing.assert_array_equal((d >= lo) & (d <= hi), valid64(d, range_min, range_max))
    np.testing.assert_array_equal(valid_depth(d, range_min, range_max), valid64(d, range_min, range_max))
    # Any other dtype goes through float64, to the same answer.
    np.testing.assert_array_equal(valid_depth(d.astype(np.float64), range_min, range_max),
                                  valid64(d, range_min, range_max))


def test_float32_bounds_round_inwards():
    # The float32 nearest 0.7 lies below it, the one nearest 2.9 above it: both are outside the
    # range, although a float32 comparison with the rounded bounds would let them in.
    below, above = np.float32(0.7), np.float32(2.9)
    assert float(below) < 0.7 and float(above) > 2.9
    lo, hi = float32_range(0.7, 2.9)
    assert lo == np.nextafter(below, np.float32(1)) and hi == np.nextafter(above, np.float32(0))
    d = np.array([below, lo, hi, above], np.float32)
    np.testing.assert_array_equal(valid_depth(d, 0.7, 2.9), [False, True, True, False])
    # Exact float32 bounds are kept; bounds outside the float32 range clamp to its ends.
    assert float32_range(0.5, 3.0) == (np.float32(0.5), np.float32(3.0))
    lo, hi = float32_range(0.0, 1e300)
    assert lo == np.nextafter(np.float32(0), np.float32(1)) and hi == np.finfo(np.float32).max


patch_values = st.one_of(
    st.floats(0.0, 5.0, width=32),
    st.sampled_from([0.0, -0.0, -1.0, np.nan, np.inf, -np.inf, 1e-4, 100.0, 3.4028235e38,
                     np.float32(0.1), np.float32(3.0), 0.099999994, 3.0000002]),
)


@settings(deadline=None, derandomize=True, max_examples=150)
@given(arrays(np.float32, st.tuples(st.integers(1, 4), st.integers(1, 6), st.integers(1, 6)), elements=patch_values),
       constants, st.floats(0.2, 2.0), st.booleans())
def test_normalize_depth_is_the_float64_computation_bit_for_bit(d, c, fallback, as_float64):
    d = d.astype(np.float64) if as_float64 else d
    out, lo, hi = normalize_depth(d, **c, fallback=fallback)
    ref_out, ref_lo, ref_hi = normalize64(d, **c, fallback=fallback)
    assert out.dtype == np.float32 and lo.dtype == hi.dtype == np.float64
    np.testing.assert_array_equal(_bits(out), _bits(ref_out))
    np.testing.assert_array_equal(_bits(lo), _bits(ref_lo))
    np.testing.assert_array_equal(_bits(hi), _bits(ref_hi))


def test_normalize_depth_at_the_range_ends_and_beyond_float32():
    below, above = np.float32(0.7), np.float32(2.9)  # just outside [0.7, 2.9] (see above)
    lo, hi = float32_range(0.7, 2.9)  # just inside
    d = np.array([[below, lo, 1.5], [hi, above, 1e-45]], np.float32)
    out, lo_p, hi_p = normalize_depth(d, 0.7, 2.9, 0.1, 0.2)
    np.testing.assert_array_equal(out != 0, [[False, True, True], [True, False, False]])
    ref = normalize64(d[None], 0.7, 2.9, 0.1, 0.2, fallback=np.nan)
    np.testing.assert_array_equal(_bits(out), _bits(ref[0][0]))
    assert (lo_p, hi_p) == (ref[1][0], ref[2][0])
    huge = np.array([[1e300, 0.5], [np.nan, 2.0]])  # float64 beyond the float32 range
    np.testing.assert_array_equal(_bits(normalize_depth(huge, 0.1, 1e301, 0.1, 0.2)[0]),
                                  _bits(normalize64(huge[None], 0.1, 1e301, 0.1, 0.2, np.nan)[0][0]))


@settings(deadline=None, derandomize=True, max_examples=100)
@given(arrays(np.float32, (3, 4, 5), elements=st.floats(-0.25, 1.25, width=32)),
       arrays(np.float64, 3, elements=st.floats(-1.0, 3.0)), arrays(np.float64, 3, elements=st.floats(0.0, 4.0)))
def test_denormalize_depth_is_the_float64_computation_bit_for_bit(x, lo, width):
    hi = lo + width
    ref = (lo[:, None, None] + x.astype(np.float64) * (hi - lo)[:, None, None]).astype(np.float32)
    np.testing.assert_array_equal(_bits(denormalize_depth(x, lo, hi)), _bits(ref))
    np.testing.assert_array_equal(_bits(denormalize_depth(x[:, None], lo, hi)[:, 0]), _bits(ref))  # (B, 1, P, P)
    single = (lo[0] + x[0].astype(np.float64) * (hi[0] - lo[0])).astype(np.float32)
    np.testing.assert_array_equal(_bits(denormalize_depth(x[0], float(lo[0]), float(hi[0]))), _bits(single))
