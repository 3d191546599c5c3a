"""Tests of transnet_infer.inputs: the boundary checks, alone and as the Estimator reports them."""

from __future__ import annotations

import tracemalloc
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer.errors import InputError
from transnet_infer.inputs import (
    K_BOTTOM_ROW_TOLERANCE,
    check_depth,
    check_int,
    check_intrinsics,
    is_integer,
    is_number,
)

H, W = 48, 64
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def frame():
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.8, np.float32)
    label = np.zeros((H, W), np.int32)
    label[10:30, 20:40] = 3
    return rgb, depth, label


@pytest.mark.parametrize(
    ("value", "minimum", "ok"),
    [(3, 1, True), (np.int64(3), 1, True), (0, 0, True), (0, 1, False), (True, 0, False), (np.bool_(True), 0, False),
     (2.0, 1, False), ("3", 1, False), (None, 1, False)],
)
def test_check_int(value, minimum, ok):
    if ok:
        assert check_int(value, "n", minimum) == value and type(check_int(value, "n", minimum)) is int
    else:
        with pytest.raises(InputError) as info:
            check_int(value, "n", minimum)
        assert info.value.argument == "n"


def test_none_passes_only_when_allowed_and_bools_are_neither_ints_nor_numbers():
    assert check_int(None, "n", allow_none=True) is None
    assert not is_integer(True) and not is_number(False) and is_number(np.float32(0.5)) and is_integer(np.uint8(1))


def test_check_intrinsics_returns_a_float64_copy():
    Ki = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=np.int32)
    k = check_intrinsics(Ki)
    assert k.dtype == np.float64
    k[0, 0] = 1.0
    assert Ki[0, 0] == 500


@pytest.mark.parametrize(
    ("Kbad", "problem"),
    [
        (np.eye(3)[:2], "shape"),
        ([[500, 0, 320], [0, np.nan, 240], [0, 0, 1]], "NaN"),
        ([[0, 0, 320], [0, 500, 240], [0, 0, 1]], "fx and fy"),
        ([[500, 0, 320], [0, -500, 240], [0, 0, 1]], "fx and fy"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 2]], "bottom row"),
        ([[500, 0, 320], [0, 500, 240], [0.1, 0, 1]], "bottom row"),
        ([[1, 1, 320], [1, 1, 240], [0, 0, 1]], "singular"),
        ("not a matrix", "numeric"),
    ],
)
def test_bad_intrinsics_are_refused(Kbad, problem):
    with pytest.raises(InputError, match=problem) as info:
        check_intrinsics(Kbad, argument="camera.K")
    assert info.value.argument == "camera.K"


def test_non_finite_entries_are_named():
    bad = K.copy()
    bad[0, 2] = np.nan
    bad[1, 1] = np.inf
    with pytest.raises(InputError) as info:
        check_intrinsics(bad)
    assert "K[0, 2] = nan" in info.value.problem and "K[1, 1] = inf" in info.value.problem
    assert "shape" not in info.value.problem


def test_the_bottom_row_tolerance_is_one_rule_and_the_result_is_exact():
    near = K.copy()
    near[2] = (K_BOTTOM_ROW_TOLERANCE / 2, 0.0, 1.0 - K_BOTTOM_ROW_TOLERANCE / 2)
    np.testing.assert_array_equal(check_intrinsics(near)[2], [0.0, 0.0, 1.0])
    far = K.copy()
    far[2, 2] = 1.0 + 10 * K_BOTTOM_ROW_TOLERANCE
    with pytest.raises(InputError, match="bottom row"):
        check_intrinsics(far)


@pytest.mark.parametrize(("cx", "cy", "ok"), [(5000.0, -3000.0, False), (-W - 1.0, 24.0, False),
                                                (32.0, 2 * H + 1.0, False), (-W, 2 * H, True), (2 * W, -H, True)])
def test_a_principal_point_far_outside_the_image_is_refused(cx, cy, ok):
    k = K.copy()
    k[0, 2], k[1, 2] = cx, cy
    if ok:
        check_intrinsics(k, image_shape=(H, W))
        return
    with pytest.raises(InputError) as info:
        check_intrinsics(k, image_shape=(H, W))
    msg = str(info.value)
    assert info.value.argument == "K" and f"({cx:g}, {cy:g})" in msg and f"{W} x {H} image" in msg


def test_the_estimator_refuses_a_far_principal_point_naming_k(est, frame):
    rgb, depth, label = frame
    k = K.copy()
    k[0, 2], k[1, 2] = 5000.0, -3000.0
    with pytest.raises(InputError, match=r"principal point .*\(5000, -3000\).* 64 x 48 image") as info:
        est.estimate(rgb, depth, k, label, {3: "bowl"})
    assert info.value.argument == "K"


def test_depth_out_of_range_names_the_depths_found_and_the_likely_unit(est, frame):
    rgb, _, label = frame
    depth_mm = np.full((H, W), 800, np.uint16)
    with pytest.raises(InputError) as info:
        est.estimate(rgb, depth_mm, K, label, {3: "bowl"}, depth_unit=1.0)
    msg = info.value.problem
    assert info.value.argument == "depth"
    assert "found span [800, 800] m" in msg and "depth_unit 1.0" in msg and "0.001" in msg
    with pytest.raises(InputError, match=r"found span \[0\.0008, 0\.0008\] m.*nearer"):
        est.stage1(rgb, depth_mm, label, {3: "bowl"}, depth_unit=1e-6)


# ---- check_depth against the float64 computation it replaced, bit for bit ----------------------


def depth_reference(depth: np.ndarray, depth_unit) -> np.ndarray:
    """The depth in metres as check_depth computed it on a float64 copy of the whole frame."""
    d = depth.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        if depth_unit is not None:
            d *= float(depth_unit)
        d[~(np.isfinite(d) & (d > 0))] = 0.0
        metres = d.astype(np.float32)
    metres[~np.isfinite(metres)] = 0.0
    return metres


def _same_bits(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
    np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))


SPECIAL = [0.0, -0.0, -1.0, np.nan, np.inf, -np.inf, 1e-46, 1e-45, 0.8, 3.4028235e38]
SPECIAL64 = SPECIAL + [1e-300, -1e-300, 3.4028235677973366e38, 3.5e38, 1e300, 0.1, 1 / 3]


@settings(deadline=None, derandomize=True, max_examples=150)
@given(st.sampled_from([np.float16, np.float32, np.float64]), st.sampled_from([None, 0.001, 1.0, 1e-30, 1e30]),
       st.data())
def test_float_depth_in_metres_is_the_float64_computation_bit_for_bit(dtype, depth_unit, data):
    values = st.one_of(st.sampled_from(SPECIAL64 if dtype == np.float64 else SPECIAL),
                       st.floats(-2.0, 10.0, width=16 if dtype == np.float16 else 64))
    with np.errstate(over="ignore"):
        depth = np.array(data.draw(st.lists(values, min_size=12, max_size=12)), dtype=dtype).reshape(3, 4)
    depth.flat[0] = 0.5  # one valid pixel: a map without any is refused
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = check_depth(depth, (3, 4), depth_unit)
    _same_bits(got, depth_reference(depth, depth_unit))
    assert np.all(got >= 0) and not np.any(np.signbit(got)) and np.all(np.isfinite(got))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int32, np.int64, np.uint64])
@pytest.mark.parametrize("depth_unit", [0.001, 1.0, 1 / 3, 1e-40, 1e35])
def test_integer_depth_times_its_unit_is_the_float64_computation_bit_for_bit(dtype, depth_unit):
    info = np.iinfo(dtype)
    rng = np.random.default_rng(int(np.log10(depth_unit) * 7) % 1000)
    depth = rng.integers(info.min, info.max, (5, 6), dtype=dtype, endpoint=True)
    depth.flat[:4] = [0, 1, info.max, info.min]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            got = check_depth(depth, (5, 6), depth_unit)
        except InputError:  # e.g. 1e-40 m per unit: every value underflows float32
            assert not depth_reference(depth, depth_unit).any()
            return
    _same_bits(got, depth_reference(depth, depth_unit))


def test_depth_beyond_float32_or_below_its_smallest_value_is_invalid():
    depth = np.array([[1e300, 3.5e38, 3.4028234663852886e38], [1e-300, -1e-300, 0.8]])
    got = check_depth(depth, (2, 3), None)
    _same_bits(got, np.float32([[0.0, 0.0, 3.4028234663852886e38], [0.0, 0.0, 0.8]]))
    _same_bits(check_depth(np.uint16([[1000, 1]]), (1, 2), 1e36), np.float32([[0.0, 1e36]]))  # 1e39 m: inf
    with pytest.raises(InputError, match="no valid pixel"):
        check_depth(np.array([[1e300, -0.0, np.nan]]), (1, 3), None)


def test_check_depth_does_not_copy_the_frame_in_float64():
    """docs/RELIABILITY.md: an 8K frame's float64 copy is 265 MB; the conversion needs none."""
    depth = np.full((1000, 1000), 800, np.uint16)
    depth[::7] = 0
    for source, unit in ((depth, 0.001), (depth.astype(np.float64) / 1000, None), (depth / 1000, 1.0)):
        tracemalloc.start()
        check_depth(source, source.shape, unit)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        # The float32 result (4 MB) and two boolean maps (1 MB each); a float64 copy alone is 8 MB.
        assert peak < 7e6, (source.dtype, unit, peak)
