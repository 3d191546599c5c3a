"""Tests of transnet_infer.pipeline.support: the plane an instance stands on, from the raw depth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer import Estimator, InputError
from transnet_infer.pipeline.support import support_normal

H, W = 240, 320
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def plane_depth(normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Depth of the plane through ``point`` with ``normal`` along every pixel's ray (float64)."""
    v, u = np.mgrid[:H, :W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)
    return (normal @ point) / (rays @ normal)


def table_normal(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """A table seen from above and in front: its normal points up and toward the camera."""
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    n = np.array([np.sin(t) * np.cos(a), -np.cos(t), -np.sin(t) * np.sin(a) - 0.5])
    return n / np.linalg.norm(n)


def disc(cu: float, cv: float, r: float) -> np.ndarray:
    v, u = np.mgrid[:H, :W]
    return (u - cu) ** 2 + (v - cv) ** 2 < r**2


@settings(deadline=None, derandomize=True, max_examples=40)
@given(st.floats(0.0, 30.0), st.floats(0.0, 360.0), st.floats(0.5, 1.5), st.integers(0, 2**31 - 1))
def test_the_normal_of_a_noisy_table_around_a_glass_hole(tilt, azimuth, distance, seed):
    n = table_normal(tilt, azimuth)
    depth = plane_depth(n, np.array([0.0, 0.0, distance]))
    rng = np.random.default_rng(seed)
    depth = (depth + rng.normal(0.0, 0.001, depth.shape)).astype(np.float32)  # 1 mm sensor noise
    mask = disc(160, 120, 25)
    depth[mask] = 0.0  # glass: no return
    depth[rng.random(depth.shape) < 0.2] = 0.0  # and holes elsewhere
    got = support_normal(depth, K, mask, 0, 7)
    assert got is not None and abs(np.linalg.norm(got) - 1) < 1e-12
    assert np.degrees(np.arccos(min(1.0, got @ n))) < 1.0  # oriented like n: toward the camera


def test_other_surfaces_in_the_ring_do_not_move_the_table():
    n = table_normal(10.0, 30.0)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.9])).astype(np.float32)
    mask = disc(160, 120, 25)
    depth[mask] = 0.0
    # An opaque neighbour filling a third of the ring, nearer to the camera, and a wall-like patch.
    depth[95:150, 175:200] = 0.7
    depth[90:100, 130:190] = np.linspace(1.0, 1.3, 60, dtype=np.float32)
    got = support_normal(depth, K, mask, 0, 7)
    assert np.degrees(np.arccos(min(1.0, got @ n))) < 0.1


def test_no_answer_without_enough_depth_around_and_the_same_answer_for_the_same_key():
    n = table_normal(5.0, 0.0)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.9])).astype(np.float32)
    depth += np.random.default_rng(1).normal(0, 0.002, depth.shape).astype(np.float32)
    mask = disc(160, 120, 25)
    empty = depth.copy()
    empty[disc(160, 120, 60)] = 0.0  # the sensor saw nothing around the object
    assert support_normal(empty, K, mask, 0, 7) is None
    a, b = support_normal(depth, K, mask, 0, 7), support_normal(depth, K, mask, 0, 7)
    assert np.array_equal(a, b)
    # A mask at the image border: the ring is cut, not wrapped.
    assert support_normal(depth, K, disc(3, 3, 10), 0, 7) is not None


def test_the_estimator_takes_the_table_normal_as_z_when_the_network_is_near_it(monkeypatch):
    n = table_normal(20.0, 45.0)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.8])).astype(np.float32)
    mask = disc(160, 120, 20)
    depth[mask] = 0.0
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    label = mask.astype(np.int32) * 4
    plain = Estimator(upright_within=None).estimate(rgb, depth, K, label, {4: "bottle"}).instances[0]
    from transnet_infer.pipeline.rotation import rotation_from_axes

    angle = np.degrees(np.arccos(np.clip(plain.R[:, 2] @ n, -1, 1)))
    near = Estimator(upright_within=min(90.0, angle + 1)).estimate(rgb, depth, K, label, {4: "bottle"}).instances[0]
    normal = support_normal(depth, K, mask, 0, 4)
    np.testing.assert_allclose(near.R, rotation_from_axes(normal, plain.R[:, 0], 1.0, 0.0), atol=1e-12)
    assert np.degrees(np.arccos(min(1.0, near.R[:, 2] @ n))) < 0.5
    np.testing.assert_array_equal(near.t, plain.t)  # only the rotation changes
    np.testing.assert_array_equal(near.size, plain.size)
    if angle > 1:
        far = Estimator(upright_within=angle - 1).estimate(rgb, depth, K, label, {4: "bottle"}).instances[0]
        np.testing.assert_array_equal(far.R, plain.R)  # farther than the bound: the network's z


@pytest.mark.parametrize("value", [-1.0, 91.0, float("nan"), "30", True])
def test_upright_within_is_checked(value):
    with pytest.raises(InputError, match="upright_within"):
        Estimator(upright_within=value)


def test_zero_turns_the_support_plane_off():
    assert Estimator(upright_within=0).upright_within is None
    assert Estimator().upright_within == 30.0
