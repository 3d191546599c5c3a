"""Tests of transnet_infer.pipeline.support: the plane an instance stands on, from the raw depth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer import Estimator, InputError
from transnet_infer.pipeline import support
from transnet_infer.pipeline.support import Plane, rest_on, support_plane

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
    got = support_plane(depth, K, mask, 0, 7)
    assert got is not None and abs(np.linalg.norm(got.normal) - 1) < 1e-12
    assert np.degrees(np.arccos(min(1.0, got.normal @ n))) < 1.0  # oriented like n: toward the camera
    # The offset: the analytic plane's distance from the camera, within the sensor noise.
    assert abs(got.offset - n @ np.array([0.0, 0.0, distance])) < 0.002


def test_other_surfaces_in_the_ring_do_not_move_the_table():
    n = table_normal(10.0, 30.0)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.9])).astype(np.float32)
    mask = disc(160, 120, 25)
    depth[mask] = 0.0
    # An opaque neighbour filling a third of the ring, nearer to the camera, and a wall-like patch.
    depth[95:150, 175:200] = 0.7
    depth[90:100, 130:190] = np.linspace(1.0, 1.3, 60, dtype=np.float32)
    got = support_plane(depth, K, mask, 0, 7)
    assert np.degrees(np.arccos(min(1.0, got.normal @ n))) < 0.1
    assert abs(got.offset - n @ np.array([0.0, 0.0, 0.9])) < 1e-4


def test_no_answer_without_enough_depth_around_and_the_same_answer_for_the_same_key():
    n = table_normal(5.0, 0.0)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.9])).astype(np.float32)
    depth += np.random.default_rng(1).normal(0, 0.002, depth.shape).astype(np.float32)
    mask = disc(160, 120, 25)
    empty = depth.copy()
    empty[disc(160, 120, 60)] = 0.0  # the sensor saw nothing around the object
    assert support_plane(empty, K, mask, 0, 7) is None
    a, b = support_plane(depth, K, mask, 0, 7), support_plane(depth, K, mask, 0, 7)
    assert np.array_equal(a.normal, b.normal) and a.offset == b.offset
    # A mask at the image border: the ring is cut, not wrapped.
    assert support_plane(depth, K, disc(3, 3, 10), 0, 7) is not None


def glass_on_table(tilt: float, azimuth: float):
    """(table normal, raw depth, mask, rgb, label) of one glass instance (key 4) on a table 0.8 m away."""
    n = table_normal(tilt, azimuth)
    depth = plane_depth(n, np.array([0.0, 0.0, 0.8])).astype(np.float32)
    mask = disc(160, 120, 20)
    depth[mask] = 0.0
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    return n, depth, mask, rgb, mask.astype(np.int32) * 4


def test_the_estimator_takes_the_table_normal_as_z_when_the_network_is_near_it(monkeypatch):
    # A synthetic frame's network answer need not be near the table: no bound on the move here
    # (test_a_plane_farther_than_the_bound_leaves_t tests the bound).
    monkeypatch.setattr(support, "MAX_SHIFT_M", 1.0)
    n, depth, mask, rgb, label = glass_on_table(20.0, 45.0)
    plain = Estimator(upright_within=None).estimate(rgb, depth, K, label, {4: "water_cup"}).instances[0]
    from transnet_infer.pipeline.rotation import rotation_from_axes

    angle = np.degrees(np.arccos(np.clip(plain.R[:, 2] @ n, -1, 1)))
    near = Estimator(upright_within=min(90.0, angle + 1)).estimate(rgb, depth, K, label, {4: "water_cup"}).instances[0]
    fitted = support_plane(depth, K, mask, 0, 4)
    np.testing.assert_allclose(near.R, rotation_from_axes(fitted.normal, plain.R[:, 0], 1.0, 0.0), atol=1e-12)
    assert np.degrees(np.arccos(min(1.0, near.R[:, 2] @ n))) < 0.5
    # t slides along its ray, half way to where the box's bottom face lies on the analytic table.
    on_table = plain.t * (n @ np.array([0.0, 0.0, 0.8]) + plain.size[2] / 2) / (n @ plain.t)
    np.testing.assert_allclose(near.t, (plain.t + on_table) / 2, atol=2e-5)
    # The height then reaches from that centre down to the table; the footprint is the network's.
    np.testing.assert_array_equal(near.size[:2], plain.size[:2])
    assert abs(near.size[2] - 2 * (n @ near.t - n @ np.array([0.0, 0.0, 0.8]))) < 2e-5
    if angle > 1:
        far = Estimator(upright_within=angle - 1).estimate(rgb, depth, K, label, {4: "water_cup"}).instances[0]
        np.testing.assert_array_equal(far.R, plain.R)  # farther than the bound: the network's z


def test_a_plane_farther_than_the_bound_leaves_t(monkeypatch):
    _, depth, mask, rgb, label = glass_on_table(10.0, 0.0)

    def estimate(within, bound):
        monkeypatch.setattr(support, "MAX_SHIFT_M", bound)
        return Estimator(upright_within=within).estimate(rgb, depth, K, label, {4: "water_cup"}).instances[0]

    plain = estimate(None, 1.0)
    rested = rest_on(plain.t, plain.size[2], support_plane(depth, K, mask, 0, 4))
    move = np.linalg.norm(rested - plain.t)
    inside, outside = estimate(90.0, 1.01 * move), estimate(90.0, 0.99 * move)
    np.testing.assert_allclose(inside.t, plain.t + 0.5 * (rested - plain.t), atol=1e-12)
    assert inside.size[2] != plain.size[2]
    np.testing.assert_array_equal(outside.t, plain.t)
    np.testing.assert_array_equal(outside.size, plain.size)
    np.testing.assert_array_equal(outside.R, inside.R)  # the bound is on t alone
    # The manifest's rest weight of the bottle is 0: its t and size stay the network's.
    assert Estimator().manifest.category("bottle").rest_weight == 0.0
    monkeypatch.setattr(support, "MAX_SHIFT_M", 1.0)
    bottle = Estimator(upright_within=None).estimate(rgb, depth, K, label, {4: "bottle"}).instances[0]
    upright = Estimator(upright_within=90.0).estimate(rgb, depth, K, label, {4: "bottle"}).instances[0]
    np.testing.assert_array_equal(upright.t, bottle.t)
    np.testing.assert_array_equal(upright.size, bottle.size)
    assert not np.array_equal(upright.R, bottle.R)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@settings(deadline=None, derandomize=True, max_examples=200)
@given(st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1),
       st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.2, 3.0)),
       st.floats(-2.0, 2.0), st.floats(0.0, 0.5))
def test_rest_on_puts_the_box_bottom_on_the_plane_along_the_ray(normal, t, offset, height):
    plane = Plane(_unit(normal), offset)
    t = np.array(t)
    got = rest_on(t, height, plane)
    cos = plane.normal @ t / np.linalg.norm(t)
    if got is None:
        # Only a grazing ray or a point behind the camera has no answer.
        assert abs(cos) < support.MIN_RAY_COS or (offset + height / 2) / cos <= 0
        return
    assert abs(cos) >= support.MIN_RAY_COS
    assert np.linalg.norm(np.cross(got, _unit(t))) <= 1e-9 * np.linalg.norm(got) and got @ t >= 0  # on t's ray
    # Its height above the plane, measured independently: the distance to the plane's nearest point.
    foot = got - (plane.normal @ got - offset) * plane.normal
    assert abs(plane.normal @ (got - foot) - height / 2) < 1e-9 * max(1.0, np.linalg.norm(got))


@pytest.mark.parametrize("value", [-1.0, 91.0, float("nan"), "30", True])
def test_upright_within_is_checked(value):
    with pytest.raises(InputError, match="upright_within"):
        Estimator(upright_within=value)


def test_zero_turns_the_support_plane_off():
    assert Estimator(upright_within=0).upright_within is None
    assert Estimator().upright_within == 30.0
