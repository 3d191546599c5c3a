"""Tests of transnet_infer.pipeline.points: reproducible sampling and the generalized point cloud."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer.errors import InputError
from transnet_infer.pipeline import points
from transnet_infer.pipeline.crop import CropBox
from transnet_infer.pipeline.points import POINT_FEATURES, point_cloud, sample_indices, translation_prior


def valid_pixels(mask_patch, depth_patch) -> np.ndarray:
    """Pixels that may be sampled: inside the mask with finite completed depth > 0."""
    d = np.asarray(depth_patch)
    return np.asarray(mask_patch, dtype=bool) & np.isfinite(d) & (d > 0)


def random_valid(p: int, fraction: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((p, p)) < fraction


def test_same_seed_and_key_give_the_same_samples_and_others_differ():
    valid = random_valid(32, 0.3, 0)
    a = sample_indices(valid, 128, seed=7, key=41)
    np.testing.assert_array_equal(a, sample_indices(valid.copy(), 128, seed=7, key=41))
    assert not np.array_equal(a, sample_indices(valid, 128, seed=7, key=42))
    assert not np.array_equal(a, sample_indices(valid, 128, seed=8, key=41))
    assert a.dtype == np.int64 and a.shape == (128,)


def test_enough_pixels_are_drawn_without_replacement():
    valid = random_valid(32, 0.3, 1)
    idx = sample_indices(valid, 200, seed=0, key=3)
    assert len(np.unique(idx)) == 200
    assert valid.reshape(-1)[idx].all()
    exact = sample_indices(valid, int(valid.sum()), seed=0, key=3)
    np.testing.assert_array_equal(np.sort(exact), np.flatnonzero(valid))


def test_too_few_pixels_are_all_used_then_drawn_with_replacement():
    # 40 valid pixels, 50 samples: plain drawing with replacement would miss about 11 of them.
    valid = np.zeros((16, 16), dtype=bool)
    valid[3:7, 4:14] = True
    idx = sample_indices(valid, 50, seed=1, key=0)
    assert idx.shape == (50,)
    np.testing.assert_array_equal(np.unique(idx), np.flatnonzero(valid))


def test_sampling_is_uniform_over_the_valid_pixels():
    # 20 valid pixels, 5 drawn per key: each pixel is drawn 2000 * 5 / 20 = 500 times on average
    # (standard deviation about 19); a sampler that favours low indices fails by far.
    valid = np.zeros((8, 8), dtype=bool)
    valid.reshape(-1)[np.arange(0, 60, 3)] = True
    counts = np.zeros(64)
    for key in range(2000):
        np.add.at(counts, sample_indices(valid, 5, seed=0, key=key), 1)
    assert np.all(counts[~valid.reshape(-1)] == 0)
    assert np.all(np.abs(counts[valid.reshape(-1)] - 500) < 100)


@pytest.mark.parametrize(
    ("args", "argument"),
    [
        ((np.zeros((4, 4), bool), 8, 0, 0), "mask"),
    ],
)
def test_sample_indices_errors(args, argument):
    with pytest.raises(InputError) as info:
        sample_indices(*args)
    assert info.value.argument == argument


def test_valid_pixels_needs_mask_and_positive_finite_depth():
    mask = np.array([[True, True, True, True], [True, False, True, True]])
    depth = np.array([[1.0, 0.0, np.nan, -2.0], [np.inf, 1.0, 0.5, 2.0]], dtype=np.float32)
    np.testing.assert_array_equal(valid_pixels(mask, depth), [[True, False, False, False], [False, False, True, True]])


@st.composite
def plane_scenes(draw):
    fx, fy = draw(st.floats(200.0, 1500.0)), draw(st.floats(200.0, 1500.0))
    K = np.array([[fx, 0.0, draw(st.floats(100.0, 700.0))], [0.0, fy, draw(st.floats(100.0, 700.0))], [0, 0, 1]])
    f = min(fx, fy)
    box = CropBox(
        cx=K[0, 2] + draw(st.floats(-0.3, 0.3)) * f,
        cy=K[1, 2] + draw(st.floats(-0.3, 0.3)) * f,
        side=draw(st.floats(0.05, 0.4)) * f,
        patch_size=draw(st.integers(8, 32)),
    )
    plane = (draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(0.3, 3.0)))
    return K, box, plane, draw(st.integers(1, 400)), draw(st.integers(0, 2**31))


@settings(deadline=None, derandomize=True, max_examples=60)
@given(plane_scenes())
def test_point_cloud_of_a_plane(scene):
    K, box, (a, b, c), n, seed = scene
    p = box.patch_size
    u, v = box.patch_pixel_centres()
    # Independent geometry: rays by a linear solve, depth where the ray meets z = a x + b y + c.
    d = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(p * p)])).T  # (P*P, 3), d_z = 1
    depth = (c / (1.0 - a * d[:, 0] - b * d[:, 1])).reshape(p, p)
    normal = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    normals = np.broadcast_to(-normal, (p, p, 3))  # toward the camera
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (p, p, 3), dtype=np.uint8)
    mask = rng.random((p, p)) < 0.6
    mask[p // 2, p // 2] = True
    idx = sample_indices(valid_pixels(mask, depth), n, seed, key=5)

    features, xyz = point_cloud(rgb, depth, normals, u, v, K, idx)
    assert features.shape == (n, 10) and features.dtype == np.float32
    assert xyz.shape == (n, 3) and xyz.dtype == np.float64
    np.testing.assert_allclose(xyz[:, 2], a * xyz[:, 0] + b * xyz[:, 1] + c, rtol=1e-10, atol=1e-12)
    analytic = depth.reshape(-1)[idx, None] * d[idx]
    np.testing.assert_allclose(xyz, analytic, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(translation_prior(xyz), analytic.mean(axis=0), rtol=1e-9, atol=1e-12)

    assert POINT_FEATURES == ("r", "g", "b", "depth", "nx", "ny", "nz", "rx", "ry", "rz")
    np.testing.assert_allclose(features[:, 0:3], rgb.reshape(-1, 3)[idx] / 255.0, atol=1e-7)
    np.testing.assert_allclose(features[:, 3], depth.reshape(-1)[idx], rtol=1e-6)
    np.testing.assert_allclose(features[:, 4:7], np.broadcast_to(-normal, (n, 3)), atol=1e-7)
    rays = features[:, 7:10].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(rays, analytic / np.linalg.norm(analytic, axis=1, keepdims=True), atol=1e-6)
    assert np.all(np.sum(rays * features[:, 4:7], axis=1) <= 0)  # normals face the camera


@settings(deadline=None, derandomize=True, max_examples=30)
@given(st.integers(0, 2**31), st.integers(1, 5), st.integers(1, 80), st.integers(4, 20))
def test_point_clouds_of_a_batch_are_those_of_each_patch_bit_for_bit(seed, b, n, p):
    """point_clouds, on any subset of a batch and a channels-first normal map's view, against
    point_cloud with each box's (P, P) grids of pixel centres."""
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(100, 900), rng.uniform(-5, 5), 320.0], [0.0, rng.uniform(100, 900), 240.0], [0, 0, 1]])
    boxes = [CropBox(rng.uniform(-50, 700), rng.uniform(-50, 500), rng.uniform(3, 400), p) for _ in range(b)]
    rgb = rng.integers(0, 256, (b, p, p, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 3.0, (b, p, p)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    normals = rng.normal(size=(b, 3, p, p)).astype(np.float32).transpose(0, 2, 3, 1)  # as stage 1 returns them
    masks = rng.random((b, p, p)) < 0.6
    patches = [i for i in range(b) if valid_pixels(masks[i], depth[i]).any() and rng.random() < 0.8]
    if not patches:
        return
    keys = rng.integers(0, 1000, b)
    idx = np.stack([sample_indices(valid_pixels(masks[i], depth[i]), n, 3, keys[i]) for i in patches])
    features, xyz = points.point_clouds(rgb, depth, normals, patches, [boxes[i] for i in patches], K, idx)
    assert features.shape == (len(patches), n, 10) and features.dtype == np.float32
    assert xyz.shape == (len(patches), n, 3) and xyz.dtype == np.float64
    for row, i in enumerate(patches):
        u, v = boxes[i].patch_pixel_centres()
        f, x = point_cloud(rgb[i], depth[i], normals[i], u, v, K, idx[row])
        np.testing.assert_array_equal(features[row].view(np.uint32), f.view(np.uint32))
        np.testing.assert_array_equal(xyz[row].view(np.uint64), x.view(np.uint64))
        np.testing.assert_array_equal(translation_prior(xyz)[row].view(np.uint64), translation_prior(x).view(np.uint64))


def test_normals_facing_away_are_flipped_toward_the_camera():
    P = 8
    K = np.array([[50.0, 0, 4], [0, 50.0, 4], [0, 0, 1]])
    v, u = np.mgrid[:P, :P].astype(np.float64)
    rgb = np.zeros((P, P, 3), np.uint8)
    depth = np.ones((P, P))
    rng = np.random.default_rng(5)
    n = rng.normal(size=(P, P, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    idx = np.arange(P * P)
    feats, _ = point_cloud(rgb, depth, n, u, v, K, idx)
    rays = np.stack([(u - 4) / 50, (v - 4) / 50, np.ones_like(u)], -1).reshape(-1, 3)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    flat = n.reshape(-1, 3)
    expected = np.where(((flat * rays).sum(1) > 0)[:, None], -flat, flat)
    assert np.allclose(feats[:, 4:7], expected, atol=1e-6)
    assert np.all((feats[:, 4:7] * rays).sum(1) <= 1e-6)
