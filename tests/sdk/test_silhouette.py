"""Tests of transnet_infer.pipeline.silhouette: the upright view of a mask and the azimuth read from bin scores."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from transnet_infer.pipeline import silhouette

finite = st.floats(-5.0, 5.0, allow_nan=False)
vectors = st.tuples(finite, finite, finite).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-2)
K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])


@given(vectors, vectors)
def test_view_frame_is_an_upright_camera_looking_at_t(t, z):
    frame = silhouette.view_frame(t, z)
    c, zh = t / np.linalg.norm(t), z / np.linalg.norm(z)
    tilt = np.linalg.norm(np.cross(c, zh))
    if tilt < silhouette.MIN_TILT * 0.999:
        assert frame is None
        return
    assume(tilt > silhouette.MIN_TILT * 1.001)
    R = frame.rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], c, atol=1e-9)
    # No roll: the view's x is horizontal and z points up in the view (image y grows downward).
    assert abs(R[:, 0] @ zh) < 1e-9 and (R.T @ zh)[1] < 0
    np.testing.assert_allclose(frame.side, R[:, 0])
    assert abs(frame.forward @ zh) < 1e-9 and frame.forward @ c > 0
    assert frame.elevation == pytest.approx(math.asin(-(c @ zh)), abs=1e-9)


@given(vectors, vectors, st.floats(-math.pi, math.pi))
def test_axis_at_inverts_azimuth(t, z, phi):
    frame = silhouette.view_frame(t, z)
    assume(frame is not None)
    x = silhouette.axis_at(phi, frame)
    assert np.linalg.norm(x) == pytest.approx(1.0)
    assert abs(x @ (z / np.linalg.norm(z))) < 1e-9
    assert abs(np.angle(np.exp(1j * (silhouette.azimuth(x, frame) - phi)))) < 1e-9


def _sphere_mask(centre: np.ndarray, radius: float, shape=(480, 640)) -> np.ndarray:
    """Pixels whose ray meets the sphere (ray-sphere test at every pixel centre, float64)."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    along = rays @ centre
    return (along > 0) & (centre @ centre - along**2 <= radius**2)


@pytest.mark.parametrize("centre", [(0.25, -0.18, 0.7), (-0.3, 0.2, 0.9), (0.0, 0.0, 0.6)])
def test_upright_view_of_an_off_axis_sphere_is_a_centred_circle(centre):
    # Off the optical axis a sphere's mask is an ellipse; seen from a camera that looks at its
    # centre it is a circle in the middle of the view, whatever the up axis.
    centre = np.array(centre)
    mask = _sphere_mask(centre, 0.06)
    v, u = np.nonzero(mask)
    window = mask[v.min() : v.max() + 1, u.min() : u.max() + 1]
    frame = silhouette.view_frame(centre, [0.1, -1.0, -0.3])
    view, half = silhouette.upright_view(window, K, (int(u.min()), int(v.min())), frame, 64, 0.8, 4)
    assert view.shape == (64, 64) and view.dtype == np.float32
    # The circle's angular radius is asin(r / d); the view is scaled so that its diameter is 0.8 of it.
    assert half == pytest.approx(math.tan(math.asin(0.06 / np.linalg.norm(centre))) / 0.8, rel=0.01)
    area = view.sum()
    assert area == pytest.approx(math.pi * (0.4 * 64) ** 2, rel=0.03)
    yy, xx = np.mgrid[0:64, 0:64] + 0.5
    cy, cx = (view * yy).sum() / area, (view * xx).sum() / area
    assert cx == pytest.approx(32, abs=0.3) and cy == pytest.approx(32, abs=0.3)
    # Equal second moments along x and y: round, not an ellipse.
    mxx, myy = (view * (xx - cx) ** 2).sum() / area, (view * (yy - cy) ** 2).sum() / area
    assert mxx == pytest.approx(myy, rel=0.02)


def test_upright_view_turns_a_vertical_post_upright():
    # A thin vertical post (world up = -y of the camera, rolled by 25 degrees): in the view its
    # pixels lie on the vertical centre line.
    roll = math.radians(25)
    up = np.array([math.sin(roll), -math.cos(roll), 0.0])
    base = np.array([0.1, 0.05, 0.8])
    pts = base + np.linspace(-0.08, 0.08, 400)[:, None] * up
    uv = pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    mask = np.zeros((480, 640), np.uint8)
    cv2.polylines(mask, [np.round(uv).astype(np.int32)], False, 1, 3)
    frame = silhouette.view_frame(base, up)
    view, _ = silhouette.upright_view(mask.astype(bool), K, (0, 0), frame, 64, 0.9, 4)
    cols = np.nonzero(view.sum(axis=0) > 0.5)[0]
    assert cols.max() - cols.min() <= 3 and abs(cols.mean() - 31.5) < 1.5
    rows = np.nonzero(view.sum(axis=1) > 0.05)[0]
    assert rows.max() - rows.min() >= 0.8 * 64


def test_upright_view_of_nothing_is_none():
    frame = silhouette.view_frame([0, 0, 1.0], [0, -1.0, 0])
    assert silhouette.upright_view(np.zeros((5, 5), bool), K, (0, 0), frame, 32, 0.8, 2) is None


@given(st.floats(-math.pi, math.pi), st.integers(0, 4), st.floats(0.5, 20.0))
def test_read_azimuth_against_a_float64_reference(peak, window, sharpness):
    bins = 36
    centres = silhouette.bin_centres(bins)
    logits = sharpness * np.cos(centres - peak)
    phi, confidence = silhouette.read_azimuth(logits.astype(np.float32), window)
    p = np.exp(logits - logits.max())
    p /= p.sum()
    k = int(np.argmax(p))
    near = [(k + j) % bins for j in range(-window, window + 1)]
    assert confidence == pytest.approx(sum(p[j] for j in near), rel=1e-5)
    ref = math.atan2(sum(p[j] * math.sin(centres[j]) for j in near), sum(p[j] * math.cos(centres[j]) for j in near))
    assert abs(np.angle(np.exp(1j * (phi - ref)))) < 1e-5
    # A symmetric peak is read where it is, to well within a bin.
    assert abs(np.angle(np.exp(1j * (phi - peak)))) < (math.pi / bins if window else 1.01 * math.pi / bins)


@given(st.floats(-math.pi, math.pi), st.integers(0, 4), st.floats(0.5, 20.0), st.floats(0.0, 1.0))
def test_read_azimuth_of_an_axis_without_sign_against_a_float64_reference(peak, window, sharpness, share):
    # Two peaks, opposite each other, of any shares: an axis up to its sign is where both point.
    bins = 72
    centres = silhouette.bin_centres(bins)
    p = (share * np.exp(sharpness * np.cos(centres - peak))
         + (1 - share) * np.exp(sharpness * np.cos(centres - peak - math.pi)))
    phi, confidence = silhouette.read_azimuth(np.log(p).astype(np.float32), window, period=2)
    p = p / p.sum()
    half = [p[j] + p[j + bins // 2] for j in range(bins // 2)]
    k = int(np.argmax(half))
    near = [(k + j) % (bins // 2) for j in range(-window, window + 1)]
    assert confidence == pytest.approx(sum(half[j] for j in near), rel=1e-5)
    # Each folded bin j stands for the azimuths 2 pi j / bins and that plus pi.
    ref = 0.5 * math.atan2(sum(half[j] * math.sin(4 * math.pi * j / bins) for j in near),
                           sum(half[j] * math.cos(4 * math.pi * j / bins) for j in near))
    assert -math.pi / 2 <= phi <= math.pi / 2
    assert abs(np.angle(np.exp(2j * (phi - ref)))) < 2e-5
    assert abs(np.angle(np.exp(2j * (phi - peak)))) / 2 < math.pi / bins * 1.01


def test_read_azimuth_refuses_another_period():
    with pytest.raises(ValueError, match="period"):
        silhouette.read_azimuth(np.zeros(8), 1, period=3)
