"""Tests of transnet_infer.pipeline.rotation: GPV-Pose rotation recovery, rotation checks, z rotations."""

from __future__ import annotations

import numpy as np
import pytest
from builders import quaternion_matrix
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from transnet_infer.errors import InputError
from transnet_infer.geometry import rot_z, rotation_problem
from transnet_infer.pipeline.rotation import footprint_axis, rotation_from_axes

finite = st.floats(-10.0, 10.0, allow_nan=False)
vectors = st.tuples(finite, finite, finite).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3)
confidence = st.floats(0.0, 1.0)
positive_confidence = st.floats(1e-6, 1.0)


quaternions = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)


def angle_between(a, b) -> float:
    """Angle of two vectors by atan2(|a x b|, a . b): stable at 0 and pi."""
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


def assert_proper(R):
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(R) - 1.0) < 1e-6


@settings(deadline=None, derandomize=True)
@given(quaternions, confidence, confidence, st.floats(0.01, 100.0), st.floats(0.01, 100.0))
def test_recovers_rotation_from_its_true_axes(q, c_z, c_x, len_z, len_x):
    R = quaternion_matrix(q)
    got = rotation_from_axes(R[:, 2] * len_z, R[:, 0] * len_x, c_z, c_x)
    np.testing.assert_allclose(got, R, atol=1e-9)


@st.composite
def noisy_axis_pairs(draw):
    z = draw(vectors)
    mode = draw(st.sampled_from(["random", "near_parallel", "parallel", "anti_parallel", "zero_x"]))
    if mode == "random":
        x = draw(vectors)
    elif mode == "near_parallel":
        eps = draw(st.floats(1e-16, 1e-4))
        sign = draw(st.sampled_from([-1.0, 1.0]))
        x = sign * draw(st.floats(0.1, 10.0)) * z + eps * draw(vectors)
    elif mode == "parallel":
        x = draw(st.floats(0.1, 10.0)) * z
    elif mode == "anti_parallel":
        x = -draw(st.floats(0.1, 10.0)) * z
    else:
        x = np.zeros(3)
    return z, x


@settings(deadline=None, derandomize=True, max_examples=300)
@given(noisy_axis_pairs(), confidence, confidence)
def test_always_a_proper_rotation(pair, c_z, c_x):
    z, x = pair
    assert_proper(rotation_from_axes(z, x, c_z, c_x))


@settings(deadline=None, derandomize=True, max_examples=200)
@given(vectors, vectors, positive_confidence, positive_confidence)
def test_more_confident_axis_moves_less_by_the_stated_shares(z, x, c_z, c_x):
    zh, xh = z / np.linalg.norm(z), x / np.linalg.norm(x)
    # arccos reference of theta: independent of the module's atan2, but imprecise near 0 and pi.
    assume(np.linalg.norm(np.cross(zh, xh)) > 1e-3)
    theta = float(np.arccos(np.clip(np.dot(zh, xh), -1.0, 1.0)))
    R = rotation_from_axes(z, x, c_z, c_x)
    moved_z = angle_between(z, R[:, 2])
    moved_x = angle_between(x, R[:, 0])
    correction = abs(theta - np.pi / 2)
    np.testing.assert_allclose(moved_z, c_x / (c_x + c_z) * correction, atol=1e-7)
    np.testing.assert_allclose(moved_x, c_z / (c_x + c_z) * correction, atol=1e-7)
    if c_z > c_x:
        assert moved_z <= moved_x + 1e-9
    # Both stay in the plane of the inputs, and move in opposite senses (away from each other when
    # acute, toward each other when obtuse): z's angle to the input x changes by z's own share.
    normal = np.cross(zh, xh) / np.linalg.norm(np.cross(zh, xh))
    assert abs(np.dot(normal, R[:, 2])) < 1e-9 and abs(np.dot(normal, R[:, 0])) < 1e-9
    expected = theta + moved_z if theta < np.pi / 2 else theta - moved_z
    np.testing.assert_allclose(angle_between(x, R[:, 2]), expected, atol=1e-7)


@settings(deadline=None, derandomize=True, max_examples=200)
@given(quaternions, st.floats(1e-11, 1e-3), st.sampled_from([1.0, -1.0]), positive_confidence, positive_confidence)
def test_nearly_parallel_axes_move_by_the_stated_shares(q, t, sign, c_z, c_x):
    # x at a known tiny angle t from z (or from -z): theta = t or pi - t without any arccos.
    frame = quaternion_matrix(q)
    z, perp = frame[:, 2], frame[:, 0]
    x = sign * np.cos(t) * z + np.sin(t) * perp
    theta = t if sign > 0 else np.pi - t
    R = rotation_from_axes(z, x, c_z, c_x)
    correction = abs(theta - np.pi / 2)
    np.testing.assert_allclose(angle_between(z, R[:, 2]), c_x / (c_x + c_z) * correction, atol=1e-9)
    np.testing.assert_allclose(angle_between(x, R[:, 0]), c_z / (c_x + c_z) * correction, atol=1e-9)
    # The plane is that of z and x, not an arbitrary one; rounding x (1e-16) tilts it by ~1e-16 / t.
    frame_y, tol = frame[:, 1], 1e-9 + 1e-14 / t
    assert abs(np.dot(frame_y, R[:, 2])) < tol and abs(np.dot(frame_y, R[:, 0])) < tol


@settings(deadline=None, derandomize=True, max_examples=200)
@given(noisy_axis_pairs(), positive_confidence)
def test_zero_x_confidence_keeps_z_exactly(pair, c_z):
    z, x = pair
    R = rotation_from_axes(z, x, c_z, 0.0)
    # Exactly the input over its Euclidean norm: no rotation, no second normalisation.
    np.testing.assert_array_equal(R[:, 2], z / np.sqrt(np.sum(z * z)))
    assert np.linalg.norm(np.cross(R[:, 2], z)) <= 1e-15 * np.linalg.norm(z)
    assert_proper(R)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize(("c_z", "c_x"), [(0.5, 0.5), (0.9, 0.1), (0.0, 0.0), (0.2, 0.0)])
def test_parallel_axes_pick_a_deterministic_plane(sign, c_z, c_x):
    z = np.array([0.3, -0.2, 0.9])
    x = sign * 2.0 * z
    R = rotation_from_axes(z, x, c_z, c_x)
    assert_proper(R)
    np.testing.assert_array_equal(R, rotation_from_axes(z, x, c_z, c_x))
    w_z = 0.5 if c_z + c_x == 0 else c_x / (c_x + c_z)
    np.testing.assert_allclose(angle_between(z, R[:, 2]), w_z * np.pi / 2, atol=1e-12)
    np.testing.assert_allclose(angle_between(x, R[:, 0]), (1 - w_z) * np.pi / 2, atol=1e-12)


def test_zero_confidences_split_equally():
    z = np.array([0.0, 0.0, 1.0])
    x = np.array([np.cos(1.0), 0.0, np.sin(1.0)])  # pi/2 - 1 rad from z
    R = rotation_from_axes(z, x, 0.0, 0.0)
    np.testing.assert_allclose(angle_between(z, R[:, 2]), angle_between(x, R[:, 0]), atol=1e-12)


def test_zero_x_keeps_z_and_zero_z_keeps_x():
    z = np.array([0.0, 0.6, 0.8])
    R = rotation_from_axes(z, np.zeros(3), 0.5, 0.5)
    assert_proper(R)
    np.testing.assert_allclose(R[:, 2], z, atol=1e-15)
    x = np.array([0.8, 0.0, -0.6])
    R = rotation_from_axes(np.zeros(3), x, 0.5, 0.5)
    assert_proper(R)
    np.testing.assert_allclose(R[:, 0], x, atol=1e-15)


def test_both_zero_axes_raise_naming_the_index():
    z = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    with pytest.raises(InputError, match=r"index \[1\]"):
        rotation_from_axes(z, np.zeros((2, 3)), [0.5, 0.5], [0.5, 0.5])


@pytest.mark.parametrize(
    ("z", "x", "c_z", "c_x", "argument"),
    [
        ([0.0, 0.0, np.nan], [1.0, 0.0, 0.0], 0.5, 0.5, "z, x"),
        ([0.0, 0.0, 1.0], [1.0, 0.0], 0.5, 0.5, "z, x"),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], -0.1, 0.5, "c_z"),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.5, np.inf, "c_x"),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.5, 0.5], 0.5, "c_z"),
    ],
)
def test_bad_inputs_raise(z, x, c_z, c_x, argument):
    with pytest.raises(InputError) as info:
        rotation_from_axes(z, x, c_z, c_x)
    assert info.value.argument == argument


def test_batch_matches_single_calls_and_accepts_column_confidences():
    rng = np.random.default_rng(3)
    z, x = rng.normal(size=(2, 4, 5, 3))
    c_z, c_x = rng.random((2, 4, 5))
    R = rotation_from_axes(z, x, c_z[..., None], c_x[..., None])
    assert R.shape == (4, 5, 3, 3) and R.dtype == np.float64
    for i in range(4):
        for j in range(5):
            single = rotation_from_axes(z[i, j], x[i, j], c_z[i, j], c_x[i, j])
            np.testing.assert_allclose(R[i, j], single, atol=1e-15)


def test_float32_network_outputs_are_accepted():
    z, x = np.float32([[0, 0, 1]]), np.float32([[1, 0.1, 0.2]])
    R = rotation_from_axes(z, x, np.float32([[0.7]]), np.float32([[0.3]]))
    assert R.shape == (1, 3, 3)
    assert_proper(R[0])


def test_rotation_problem():
    R = quaternion_matrix([0.3, -0.5, 0.2, 0.7])
    assert rotation_problem(R, 1e-6) is None
    assert "det = -1" in rotation_problem(R @ np.diag([1.0, 1.0, -1.0]), 1e-6)  # reflection
    assert "not a proper rotation" in rotation_problem(R * 1.01, 1e-6)
    assert rotation_problem(R * 1.01, 0.05) is None
    assert rotation_problem(R + 1e-8, 1e-6) is None
    bad = R.copy()
    bad[0, 0] = np.nan
    assert rotation_problem(bad, 1e-6) == "holds NaN or inf"
    assert "3 x 3" in rotation_problem(np.eye(2), 1e-6)


@settings(deadline=None, derandomize=True)
@given(st.floats(-10.0, 10.0))
def test_rot_z_turns_x_toward_y(angle):
    R = rot_z(angle)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [np.cos(angle), np.sin(angle), 0.0], atol=1e-15)
    np.testing.assert_allclose(R @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=0)
    assert_proper(R)


def test_rot_z_is_vectorised():
    angles = np.array([[0.0, 1.0], [2.0, 3.0]])
    R = rot_z(angles)
    assert R.shape == (2, 2, 3, 3)
    np.testing.assert_allclose(R[1, 0], rot_z(2.0), atol=0)
    np.testing.assert_array_equal(R[..., 2, 2], 1.0)
    assert_proper(R[1, 1])


def test_degenerate_rows_of_a_batch_do_not_change_the_others():
    """The perpendiculars are computed only for a batch with a degenerate row; each row's R is the
    same bit for bit whether it comes alone or beside degenerate rows."""
    rng = np.random.default_rng(8)
    z, x = rng.normal(size=(2, 6, 3))
    c_z, c_x = rng.random((2, 6))
    z[1] = 0.0  # zero z: x is kept
    x[3] = 0.0  # zero x: z is kept
    x[4] = -2.5 * z[4]  # anti-parallel
    R = rotation_from_axes(z, x, c_z, c_x)
    for i in range(6):
        np.testing.assert_array_equal(R[i], rotation_from_axes(z[i], x[i], c_z[i], c_x[i]))
    regular = [0, 2, 5]
    np.testing.assert_array_equal(R[regular], rotation_from_axes(z[regular], x[regular], c_z[regular], c_x[regular]))


# ---------------------------------------------------------------- footprint_axis


def _box_surface(rng, a: float, b: float, h: float, n: int) -> np.ndarray:
    """n points on the top and the four sides of an a x b x h box (object frame, z up), by area."""
    faces = [((a, b), lambda u, v: np.c_[u * a, v * b, np.full_like(u, h / 2)]),
             ((a, h), lambda u, v: np.c_[u * a, np.full_like(u, b / 2), v * h]),
             ((a, h), lambda u, v: np.c_[u * a, np.full_like(u, -b / 2), v * h]),
             ((b, h), lambda u, v: np.c_[np.full_like(u, a / 2), u * b, v * h]),
             ((b, h), lambda u, v: np.c_[np.full_like(u, -a / 2), u * b, v * h])]
    areas = np.array([w * d for (w, d), _ in faces])
    counts = rng.multinomial(n, areas / areas.sum())
    return np.concatenate([f(rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k))
                           for (_, f), k in zip(faces, counts, strict=True)])


def _plane_basis(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    zh = z / np.linalg.norm(z)
    a = np.cross(zh, [1.0, 0.0, 0.0] if abs(zh[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(zh, a)


def _rectangle(points: np.ndarray, z: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """Extents along d and across it (in the plane perpendicular to z) of the points' projection."""
    e = np.cross(z / np.linalg.norm(z), d)
    return float(np.ptp(points @ d)), float(np.ptp(points @ e))


def _brute_force_min_area(points: np.ndarray, z: np.ndarray) -> float:
    """The least area of a rectangle holding the projected points, trying every hundredth of a degree."""
    a, b = _plane_basis(z)
    angles = np.radians(np.arange(0.0, 90.0, 0.01))
    dirs = np.cos(angles)[:, None] * a + np.sin(angles)[:, None] * b
    perp = -np.sin(angles)[:, None] * a + np.cos(angles)[:, None] * b
    along, across = points @ dirs.T, points @ perp.T
    return float((np.ptp(along, axis=0) * np.ptp(across, axis=0)).min())


@settings(deadline=None, derandomize=True, max_examples=60)
@given(quaternions, st.floats(1.4, 2.5), st.floats(0.03, 0.12), st.floats(0.3, 1.5), st.integers(0, 2**31 - 1))
def test_footprint_axis_is_the_longer_side_of_a_posed_box(q, ratio, b, h_ratio, seed):
    rng = np.random.default_rng(seed)
    R = quaternion_matrix(q)
    t = rng.uniform(-0.5, 0.5, 3) + [0.0, 0.0, 1.0]
    pts = _box_surface(rng, ratio * b, b, h_ratio * b, 4000) @ R.T + t
    x = footprint_axis(pts, R[:, 2] * 3.0)
    assert abs(x @ R[:, 2]) < 1e-9 and abs(np.linalg.norm(x) - 1) < 1e-12
    assert abs(x @ R[:, 0]) > np.cos(np.radians(4.0))


@settings(deadline=None, derandomize=True, max_examples=60)
@given(quaternions, st.integers(3, 300), st.integers(0, 2**31 - 1))
def test_footprint_axis_is_the_long_side_of_the_least_rectangle_as_a_brute_force_search_finds(q, n, seed):
    rng = np.random.default_rng(seed)
    z = quaternion_matrix(q)[:, 2]
    pts = rng.normal(size=(n, 3)) * rng.uniform(0.01, 0.2, 3)
    x = footprint_axis(pts, z)
    assume(x is not None)
    along, across = _rectangle(pts, z, x)
    assert along >= across  # x is the longer side
    # No rectangle of the 0.01-degree grid is smaller (the exact optimum lies between grid angles).
    assert along * across <= _brute_force_min_area(pts, z) * (1 + 1e-9)


def test_footprint_axis_ignores_z_and_has_no_answer_without_a_longer_side():
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(-0.02, 0.02, 5), np.linspace(-0.05, 0.05, 11))
    pts = np.c_[u.ravel(), v.ravel(), rng.uniform(-1.0, 1.0, u.size)]  # a grid: no covariance of x and y
    x = footprint_axis(pts, [0.0, 0.0, 1.0])
    assert abs(abs(x[1]) - 1.0) < 1e-9  # the long side (y here), not the far longer z
    assert footprint_axis(pts[:2], [0.0, 0.0, 1.0]) is None
    assert footprint_axis(np.c_[np.zeros(10), np.zeros(10), np.arange(10.0)], [0.0, 0.0, 1.0]) is None
    square = np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 0.0]])
    assert footprint_axis(square, [0.0, 0.0, 1.0]) is None  # the same spread in every direction


def test_footprint_axis_of_a_box_seen_from_a_corner_is_its_long_side_where_the_spread_is_not():
    """The top, a long and a short side face in view, the points unevenly spread over them (as a
    camera samples faces it sees at different slants): the least rectangle is the box's
    footprint, while the direction of largest spread leans toward the short face's points."""
    rng = np.random.default_rng(0)
    a, b = 0.12, 0.09
    top = np.c_[rng.uniform(-a / 2, a / 2, 150), rng.uniform(-b / 2, b / 2, 150), np.zeros(150)]
    long_face = np.c_[rng.uniform(-a / 2, a / 2, 300), np.full(300, -b / 2), rng.uniform(-0.04, 0.0, 300)]
    short_face = np.c_[np.full(400, a / 2), rng.uniform(-b / 2, b / 2, 400), rng.uniform(-0.04, 0.0, 400)]
    pts = np.concatenate([top, long_face, short_face])
    x = footprint_axis(pts, [0.0, 0.0, 1.0])
    assert abs(x[0]) > np.cos(np.radians(0.01))
    centred = pts[:, :2] - pts[:, :2].mean(axis=0)
    spread = np.linalg.eigh(centred.T @ centred)[1][:, 1]
    assert abs(spread[0]) < np.cos(np.radians(20.0))  # the largest spread: more than 20 degrees off
