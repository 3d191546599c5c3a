"""Tests of transnet_infer.pipeline.crop: the patch <-> image map, resampling, boxes of masks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from transnet_infer.errors import InputError
from transnet_infer.pipeline.crop import CropBox, box_from_mask, crop_instance, crop_patch

H, W = 37, 52  # one odd, one even image side

boxes = st.builds(
    CropBox,
    cx=st.floats(-20.0, W + 20.0),
    cy=st.floats(-20.0, H + 20.0),
    side=st.floats(1.0, 80.0),
    patch_size=st.integers(1, 24),
)


def documented_centre(box: CropBox, i: int, j: int) -> tuple[float, float]:
    """Image point of patch pixel (i, j), written out as in docs/ARCHITECTURE.md."""
    u = box.cx - box.side / 2 + (j + 0.5) * box.side / box.patch_size
    v = box.cy - box.side / 2 + (i + 0.5) * box.side / box.patch_size
    return u, v


def pixel_ids() -> np.ndarray:
    """Float32 image whose pixel (v, u) holds 1 + v * W + u: distinct, and 0 stays 'outside'."""
    return (1 + np.arange(H * W, dtype=np.float32)).reshape(H, W)


@settings(deadline=None, derandomize=True)
@given(boxes, st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=1, max_size=20))
def test_mapping_round_trip(box, pts):
    u, v = np.array(pts).T
    i, j = box.to_patch(u, v)
    uu, vv = box.to_image(i, j)
    np.testing.assert_allclose(uu, u, atol=1e-9)
    np.testing.assert_allclose(vv, v, atol=1e-9)
    A = np.vstack([box.patch_to_image(), [0, 0, 1]])
    B = np.vstack([box.image_to_patch(), [0, 0, 1]])
    np.testing.assert_allclose(A @ B, np.eye(3), atol=1e-9)


@settings(deadline=None, derandomize=True)
@given(boxes)
def test_patch_pixel_centres_follow_the_documented_formula(box):
    u, v = box.patch_pixel_centres()
    p = box.patch_size
    assert u.shape == v.shape == (p, p) and u.dtype == np.float64
    for i, j in [(0, 0), (0, p - 1), (p - 1, 0), (p // 2, (p - 1) // 2), (p - 1, p - 1)]:
        np.testing.assert_allclose((u[i, j], v[i, j]), documented_centre(box, i, j), rtol=1e-12, atol=1e-9)
    # The affine matrix maps (x = column, y = row) to (u, v) the same way.
    A = box.patch_to_image()
    np.testing.assert_allclose(A @ [p - 1, 0, 1], documented_centre(box, 0, p - 1), atol=1e-9)
    # The patch pixels tile the box square exactly.
    half = box.side / 2
    np.testing.assert_allclose(u[0, 0] - box.scale / 2, box.cx - half, atol=1e-9)
    np.testing.assert_allclose(v[-1, -1] + box.scale / 2, box.cy + half, atol=1e-9)


def expected_nearest(box: CropBox) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force nearest sampling of pixel_ids(): ids (0 outside) and which pixels are decidable.

    Patch centres within 1e-3 px of a pixel border are left undecided (cv2 uses fixed point there).
    """
    p = box.patch_size
    ids = np.zeros((p, p), dtype=np.float32)
    decided = np.ones((p, p), dtype=bool)
    for i in range(p):
        for j in range(p):
            u, v = documented_centre(box, i, j)
            if min(abs(u - np.floor(u) - 0.5), abs(v - np.floor(v) - 0.5)) < 1e-3:
                decided[i, j] = False
                continue
            ru, rv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            if 0 <= ru < W and 0 <= rv < H:
                ids[i, j] = 1 + rv * W + ru
    return ids, decided


@settings(deadline=None, derandomize=True, max_examples=150)
@given(boxes)
def test_nearest_patch_samples_where_the_map_says(box):
    ids, decided = expected_nearest(box)
    assume(decided.mean() > 0.5)
    got = crop_patch(pixel_ids(), box, cv2.INTER_NEAREST)
    assert got.shape == (box.patch_size, box.patch_size) and got.dtype == np.float32
    np.testing.assert_array_equal(got[decided], ids[decided])


@pytest.mark.parametrize(
    "box",
    [
        CropBox(cx=10.0, cy=9.0, side=7.0, patch_size=7),  # one image pixel per patch pixel, odd
        CropBox(cx=10.5, cy=9.5, side=8.0, patch_size=8),  # the same, even
        CropBox(cx=1.0, cy=35.0, side=12.0, patch_size=6),  # partly outside, left and bottom
        CropBox(cx=50.3, cy=2.1, side=5.0, patch_size=11),  # upsampling, partly outside right/top
    ],
)
def test_known_pixels_land_in_the_right_place(box):
    ids, decided = expected_nearest(box)
    assert decided.all()
    np.testing.assert_array_equal(crop_patch(pixel_ids(), box, cv2.INTER_NEAREST), ids)
    # Masks (bool) and colour images (uint8, 3 channels) follow the same map.
    mask = (pixel_ids() % 3 == 0)
    got_mask = crop_patch(mask, box, cv2.INTER_NEAREST)
    assert got_mask.dtype == np.bool_
    np.testing.assert_array_equal(got_mask, (ids > 0) & (ids % 3 == 0))
    ids_img = pixel_ids()
    rgb = np.stack([ids_img % 256, (ids_img // 256) % 256, np.full((H, W), 7)], axis=-1).astype(np.uint8)
    got_rgb = crop_patch(rgb, box, cv2.INTER_NEAREST)
    assert got_rgb.shape == (box.patch_size, box.patch_size, 3) and got_rgb.dtype == np.uint8
    inside = ids > 0
    np.testing.assert_array_equal(got_rgb[inside, 0], ids[inside] % 256)
    np.testing.assert_array_equal(got_rgb[inside, 2], 7)
    np.testing.assert_array_equal(got_rgb[~inside], 0)


def test_identity_box_reproduces_the_image_block():
    # side = P and integer-aligned edges: the patch is exactly the block [2, 9] x [3, 10].
    box = CropBox(cx=5.5, cy=5.5, side=8.0, patch_size=8)
    img = pixel_ids()
    np.testing.assert_array_equal(crop_patch(img, box, cv2.INTER_NEAREST), img[2:10, 2:10])
    np.testing.assert_array_equal(crop_patch(img, box, cv2.INTER_LINEAR), img[2:10, 2:10])


@settings(deadline=None, derandomize=True)
@given(
    st.floats(15.0, W - 15.0),
    st.floats(15.0, H - 15.0),
    st.floats(2.0, 20.0),
    st.integers(2, 20),
    st.floats(-3.0, 3.0),
    st.floats(-3.0, 3.0),
)
def test_bilinear_patch_samples_a_linear_image_at_the_pixel_centres(cx, cy, side, p, a, b):
    # Bilinear interpolation of a linear function is exact: any offset in the sampling position
    # shows up as a value error (cv2 quantises positions to 1/32 px).
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    img = (a * u + b * v + 100.0).astype(np.float32)
    box = CropBox(cx=cx, cy=cy, side=side, patch_size=p)
    uc, vc = box.patch_pixel_centres()
    got = crop_patch(img, box, cv2.INTER_LINEAR)
    np.testing.assert_allclose(got, a * uc + b * vc + 100.0, atol=(abs(a) + abs(b)) / 32 + 1e-3)


def test_crop_patch_refuses_bad_arguments():
    box = CropBox(cx=5.0, cy=5.0, side=4.0, patch_size=4)
    with pytest.raises(InputError) as info:
        crop_patch(np.zeros((10, 10), np.float32), box, cv2.INTER_AREA)
    assert info.value.argument == "interpolation"
    with pytest.raises(InputError):
        crop_patch(np.zeros((2, 10, 10, 1), np.float32), box, cv2.INTER_NEAREST)
    with pytest.raises(InputError, match="int64"):
        crop_patch(np.zeros((10, 10), np.int64), box, cv2.INTER_NEAREST)


@pytest.mark.parametrize(
    "kwargs", [dict(side=0.0), dict(side=np.nan), dict(cx=np.inf), dict(patch_size=0), dict(patch_size=2.5)]
)
def test_crop_box_validates(kwargs):
    args = dict(cx=1.0, cy=1.0, side=2.0, patch_size=4) | kwargs
    with pytest.raises(InputError):
        CropBox(**args)


def test_crop_box_stores_a_plain_int_patch_size():
    assert type(CropBox(1.0, 1.0, 2.0, np.int64(8)).patch_size) is int


masks = st.lists(st.tuples(st.integers(0, H - 1), st.integers(0, W - 1)), min_size=1, max_size=30)


@settings(deadline=None, derandomize=True)
@given(masks, st.floats(1.0, 2.0), st.floats(0.0, 40.0), st.integers(1, 64))
def test_box_from_mask_covers_the_mask_with_the_scale(pixels, scale, min_px, p):
    mask = np.zeros((H, W), dtype=bool)
    rows, cols = np.array(pixels).T
    mask[rows, cols] = True
    box = box_from_mask(mask, scale, min_px, p)
    extent = max(cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    np.testing.assert_allclose(box.side, max(extent * scale, min_px))
    centre = ((cols.min() + cols.max()) / 2, (rows.min() + rows.max()) / 2)
    np.testing.assert_allclose((box.cx, box.cy), centre)
    assert box.patch_size == p
    # Every mask pixel's square [k - 0.5, k + 0.5] lies in the box square.
    half = box.side / 2 + 1e-9
    assert np.all(cols - 0.5 >= box.cx - half) and np.all(cols + 0.5 <= box.cx + half)
    assert np.all(rows - 0.5 >= box.cy - half) and np.all(rows + 0.5 <= box.cy + half)


def test_box_from_mask_accepts_label_values_and_jitter():
    label = np.zeros((H, W), dtype=np.uint16)
    label[10:20, 5:11] = 41  # 10 rows x 6 columns
    box = box_from_mask(label, 1.5, 4, 32)
    assert (box.cx, box.cy, box.side) == (7.5, 14.5, 15.0)
    jittered = box_from_mask(label, 1.5, 4, 32, jitter=(0.1, -0.2, 1.2))
    np.testing.assert_allclose((jittered.cx, jittered.cy, jittered.side), (7.5 + 1.5, 14.5 - 3.0, 18.0))
    # The floor still holds after a shrinking jitter.
    assert box_from_mask(label, 1.5, 12, 32, jitter=(0, 0, 0.5)).side == 12


@pytest.mark.parametrize(
    ("mask", "kwargs", "argument"),
    [
        (np.zeros((H, W), bool), {}, "mask"),
        (np.ones((H, W), bool), dict(jitter=(0.0, 0.0)), "jitter"),
        (np.ones((H, W), bool), dict(jitter=(0.0, 0.0, -1.0)), "jitter"),
    ],
)
def test_box_from_mask_errors(mask, kwargs, argument):
    args = dict(crop_scale=1.2, min_crop_px=16, patch_size=32) | kwargs
    with pytest.raises(InputError) as info:
        box_from_mask(mask, **args)
    assert info.value.argument == argument


def test_crop_instance_interpolations_and_outside_values():
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.stack([u * 4, v * 6, np.full_like(u, 200)], axis=-1).astype(np.uint8)
    depth = np.where(u < 25, 0.5, 2.0).astype(np.float32)  # a step edge
    depth[3, 30] = np.nan
    depth[4, 30] = -1.0
    depth[5, 30] = np.inf
    mask = (u > 20) & (v < 30)
    box = CropBox(cx=30.0, cy=5.0, side=30.0, patch_size=17)  # crosses the edge, pokes out at the top
    rgb_p, depth_p, mask_p = crop_instance(rgb, depth, mask, box)
    assert rgb_p.dtype == np.uint8 and rgb_p.shape == (17, 17, 3)
    assert depth_p.dtype == np.float32 and depth_p.shape == (17, 17)
    assert mask_p.dtype == np.bool_ and mask_p.shape == (17, 17)
    np.testing.assert_array_equal(rgb_p, crop_patch(rgb, box, cv2.INTER_LINEAR))
    # Nearest depth invents no value between the surfaces; invalid values and outside become 0.
    assert set(np.unique(depth_p).tolist()) <= {0.0, 0.5, 2.0}
    expected = crop_patch(np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32), box, 0)
    np.testing.assert_array_equal(depth_p, expected)
    np.testing.assert_array_equal(mask_p, crop_patch(mask, box, cv2.INTER_NEAREST))
    _, vc = box.patch_pixel_centres()
    outside = vc < -0.5
    assert outside.any()
    assert np.all(rgb_p[outside] == 0) and np.all(depth_p[outside] == 0) and not mask_p[outside].any()
