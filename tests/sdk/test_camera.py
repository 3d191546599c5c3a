"""Tests of transnet_infer.pipeline.camera against cv2.projectPoints and direct linear algebra."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from transnet_infer.errors import InputError
from transnet_infer.geometry import project
from transnet_infer.pipeline.camera import backproject, pixel_rays, rays_and_points


@st.composite
def intrinsics(draw, skew=False):
    fx = draw(st.floats(50.0, 3000.0))
    fy = draw(st.floats(50.0, 3000.0))
    cx = draw(st.floats(0.0, 2000.0))
    cy = draw(st.floats(0.0, 2000.0))
    s = draw(st.floats(-5.0, 5.0)) if skew else 0.0
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@st.composite
def points_in_front(draw):
    """(n, 3) camera-frame points with z in [0.05, 20] m inside a wide frustum."""
    n = draw(st.integers(1, 40))
    unit = arrays(np.float64, (n, 3), elements=st.floats(-1.0, 1.0))
    a = draw(unit)
    z = 0.05 + (a[:, 2] + 1.0) * 10.0
    return np.stack([a[:, 0] * 1.5 * z, a[:, 1] * 1.5 * z, z], axis=1)


def cv2_project(K, P):
    uv, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, None)
    return uv[:, 0, 0], uv[:, 0, 1]


@settings(deadline=None, derandomize=True)
@given(intrinsics(), points_in_front())
def test_backprojection_inverts_cv2_projection(K, P):
    u, v = cv2_project(K, P)
    np.testing.assert_allclose(backproject(K, u, v, P[:, 2]), P, rtol=1e-9, atol=1e-12)


@settings(deadline=None, derandomize=True)
@given(intrinsics(), points_in_front())
def test_project_agrees_with_cv2(K, P):
    u_ref, v_ref = cv2_project(K, P)
    u, v = project(K, P)
    np.testing.assert_allclose(u, u_ref, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(v, v_ref, rtol=1e-10, atol=1e-8)


@settings(deadline=None, derandomize=True)
@given(intrinsics(), points_in_front())
def test_rays_are_unit_and_point_at_the_points(K, P):
    u, v = cv2_project(K, P)
    rays = pixel_rays(K, u, v)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    direction = P / np.linalg.norm(P, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, direction, atol=1e-9)


@settings(deadline=None, derandomize=True)
@given(intrinsics(skew=True), points_in_front())
def test_skewed_intrinsics_match_a_linear_solve(K, P):
    # cv2.projectPoints ignores skew, so the reference here is K @ P and a solve with K.
    q = P @ K.T
    u, v = project(K, P)
    np.testing.assert_allclose(u, q[:, 0] / q[:, 2], rtol=1e-12)
    np.testing.assert_allclose(v, q[:, 1] / q[:, 2], rtol=1e-12)
    homog = np.stack([u, v, np.ones_like(u)])
    expected = (np.linalg.solve(K, homog) * P[:, 2]).T
    np.testing.assert_allclose(backproject(K, u, v, P[:, 2]), expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(backproject(K, u, v, P[:, 2]), P, rtol=1e-9, atol=1e-12)


def test_shapes_broadcast_and_depth_is_kept_exactly():
    K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:4, 0:5].astype(np.float64)
    z = np.full((4, 5), 0.731)
    assert pixel_rays(K, u, v).shape == (4, 5, 3)
    P = backproject(K, u, v, z)
    assert P.shape == (4, 5, 3) and P.dtype == np.float64
    np.testing.assert_array_equal(P[..., 2], z)
    uu, vv = project(K, P)
    np.testing.assert_allclose(uu, u, atol=1e-9)
    np.testing.assert_allclose(vv, v, atol=1e-9)
    # A scalar depth broadcasts over pixel arrays.
    np.testing.assert_allclose(backproject(K, u, v, 0.731), P, atol=0)
    with pytest.raises(InputError):
        pixel_rays(K, np.zeros(3), np.zeros(4))


def test_the_principal_point_looks_straight_ahead():
    K = np.array([[500.0, 0.0, 300.5], [0.0, 400.0, 200.25], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(pixel_rays(K, 300.5, 200.25), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(backproject(K, 300.5 + 500.0, 200.25, 2.0), [2.0, 0.0, 2.0])


def test_points_behind_the_camera_project_to_nan():
    K = np.diag([500.0, 500.0, 1.0])
    u, v = project(K, [[0.1, 0.2, 1.0], [0.1, 0.2, 0.0], [0.1, 0.2, -1.0]])
    assert np.isfinite(u[0]) and np.isfinite(v[0])
    assert np.all(np.isnan(u[1:])) and np.all(np.isnan(v[1:]))


@settings(deadline=None, derandomize=True)
@given(intrinsics(skew=True), points_in_front())
def test_rays_and_points_are_pixel_rays_and_backproject_bit_for_bit(K, P):
    u, v = cv2_project(K, P)
    z = P[:, 2]
    rays, points = rays_and_points(K, u, v, z)
    np.testing.assert_array_equal(rays.view(np.uint64), pixel_rays(K, u, v).view(np.uint64))
    np.testing.assert_array_equal(points.view(np.uint64), backproject(K, u, v, z).view(np.uint64))
    # Broadcast like backproject: one depth for every pixel.
    _, flat = rays_and_points(K, u, v, 1.0)
    np.testing.assert_array_equal(flat.view(np.uint64), backproject(K, u, v, 1.0).view(np.uint64))
