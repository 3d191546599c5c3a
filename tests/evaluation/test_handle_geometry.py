"""The geometry of benchmarks/handle_geometry.py: circles through three points, the handle's azimuth."""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from benchmarks.handle_geometry import angle_between, circle_through, handle_azimuth, plane_axes


@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.01, 0.3),
       st.lists(st.floats(0, 2 * np.pi), min_size=3, max_size=3, unique=True))
def test_the_circle_through_three_points_holds_them(cx, cy, r, angles):
    a = np.array(angles)
    gaps = np.abs(np.angle(np.exp(1j * (a[:, None] - a[None, :]))))[np.triu_indices(3, 1)]
    assume(gaps.min() > 0.05)  # nearly coincident points: the circle is ill-conditioned
    p = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
    centre, radius = circle_through(p)
    np.testing.assert_allclose(centre, [cx, cy], atol=1e-6)
    assert abs(radius - r) < 1e-6


def test_collinear_points_have_no_circle():
    assert circle_through(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])) is None


def mug_points(rng, radius, reach, handle_deg, view_deg, n_body=400, n_handle=40):
    """The front half of a body circle seen from ``view_deg``, and a handle loop at ``handle_deg``."""
    view = np.radians(view_deg)
    a = view + np.pi + rng.uniform(-np.pi / 2, np.pi / 2, n_body)  # the half that faces the viewer
    body = radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    h = np.radians(handle_deg)
    along = radius + rng.uniform(0.003, reach, n_handle)
    side = rng.uniform(-0.004, 0.004, n_handle)
    handle = np.stack([along * np.cos(h) - side * np.sin(h), along * np.sin(h) + side * np.cos(h)], axis=1)
    return np.concatenate([body, handle]) + rng.normal(0, 0.0005, (n_body + n_handle, 2))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.03, 0.06), st.floats(0.018, 0.032), st.floats(-180, 180), st.floats(-180, 180),
       st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.integers(0, 2**31 - 1))
def test_a_visible_handle_is_found_where_it_is(radius, reach, handle_deg, view_deg, ox, oy, seed):
    # The handle is seen where it does not hide behind the body: within 100 degrees of the viewer.
    assume(angle_between(np.radians(handle_deg), np.radians(view_deg + 180)) <= 100)
    q = mug_points(np.random.default_rng(seed), radius, reach, handle_deg, view_deg) + [ox, oy]
    found = handle_azimuth(q, tolerance=0.003)
    assert found is not None
    assert angle_between(found, np.radians(handle_deg)) < 10


def test_a_body_without_a_handle_has_none():
    q = mug_points(np.random.default_rng(0), 0.04, 0.02, 0.0, 30.0, n_handle=0)
    assert handle_azimuth(q, tolerance=0.003) is None


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_plane_axes_complete_a_right_handed_frame(v):
    z = np.array(v)
    assume(np.linalg.norm(z) > 1e-3)
    z /= np.linalg.norm(z)
    a, b = plane_axes(z)
    frame = np.stack([a, b, z], axis=1)
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-9)
    assert abs(np.linalg.det(frame) - 1) < 1e-9
