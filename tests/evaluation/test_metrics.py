"""Tests of transnet_infer.evaluation against independent references (scipy, Monte Carlo, algebra)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from builders import rot_x
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from transnet_infer.errors import InputError
from transnet_infer.evaluation import (
    METRIC_KEYS,
    Box,
    DepthAccumulator,
    NormalAccumulator,
    PoseRecord,
    box_iou,
    evaluate_poses,
    format_pixel_metrics,
    format_pose_report,
    intersection_volume,
    iou_3d,
    iou_3d_nocs,
    records_from_predictions,
    rotation_error_deg,
    translation_error_cm,
)
from transnet_infer.geometry import rot_z

# ---------------------------------------------------------------------------------------------
# helpers and strategies
# ---------------------------------------------------------------------------------------------

quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: float(np.linalg.norm(q)) > 0.2
)
sizes = st.lists(st.floats(0.01, 0.3), min_size=3, max_size=3)
offsets = st.lists(st.floats(-0.15, 0.15), min_size=3, max_size=3)


def rot_of(q) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q) / np.linalg.norm(q)).as_matrix()


def halfspaces(box: Box) -> np.ndarray:
    """scipy's form [A | b] with A x + b <= 0 for the six faces of a box."""
    rows = []
    for i in range(3):
        for sign in (1.0, -1.0):
            n = sign * box.R[:, i]
            rows.append([*n, -(n @ box.t + box.size[i] / 2)])
    return np.array(rows)


def scipy_intersection_volume(a: Box, b: Box) -> float | None:
    """Volume by HalfspaceIntersection + ConvexHull; None when the intersection is (nearly) flat."""
    hs = np.vstack([halfspaces(a), halfspaces(b)])
    A, c = hs[:, :3], hs[:, 3]
    norms = np.linalg.norm(A, axis=1)
    # Chebyshev centre: maximise r with A x + r |A_i| <= -c.
    res = linprog([0, 0, 0, -1], A_ub=np.hstack([A, norms[:, None]]), b_ub=-c,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.status != 0 or res.x[3] < 1e-5:
        return None
    pts = HalfspaceIntersection(hs, res.x[:3]).intersections
    return ConvexHull(pts).volume


def inside(box: Box, p: np.ndarray) -> np.ndarray:
    local = (p - box.t) @ box.R
    return np.all(np.abs(local) <= box.size / 2, axis=1)


def nocs_reference(gt: Box, pred: Box, axial: bool) -> float:
    """The legacy NOCS IoU written out from its description (3 x 8 corners, reductions over
    axis 0, the prediction turned about its symmetry axis by 2 pi i / 20)."""

    def corners(box: Box, extra: np.ndarray) -> np.ndarray:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]).T
        return (box.R @ extra) @ (signs * box.size[:, None] / 2) + box.t[:, None]

    def one(c1: np.ndarray, c2: np.ndarray) -> float:
        hi1, lo1, hi2, lo2 = c1.max(0), c1.min(0), c2.max(0), c2.min(0)
        ext = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
        inter = 0.0 if ext.min() < 0 else ext.prod()
        return inter / ((hi1 - lo1).prod() + (hi2 - lo2).prod() - inter)

    c_gt = corners(gt, np.eye(3))
    angles = [2 * math.pi * i / 20 for i in range(20)] if axial else [0.0]
    return max(one(corners(pred, rot_z(a)), c_gt) for a in angles)


def square_overlap(half: float, theta: float) -> float:
    """Area of a square (half side ``half``) intersected with itself turned by theta about its
    centre: the square minus four right triangles of height e = half (cos + sin - 1)."""
    e = half * (math.cos(theta) + math.sin(theta) - 1.0)
    return 4 * half**2 - 4 * e**2 / math.sin(2 * theta)


# ---------------------------------------------------------------------------------------------
# rotation and translation errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("deg", [0.5, 7.0, 45.0, 90.0, 179.0])
def test_rotation_error_known_angles(deg):
    R1 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R2 = R1 @ Rotation.from_rotvec(axis * math.radians(deg)).as_matrix()
    assert rotation_error_deg(R1, R2, "none") == pytest.approx(deg, abs=1e-6)
    # Axial: the tilt of z; the rotation's angle between the z axes, computed directly.
    tilt = math.degrees(math.acos(np.clip(R1[:, 2] @ R2[:, 2], -1, 1)))
    assert rotation_error_deg(R1, R2, "axial") == pytest.approx(tilt, abs=1e-6)


def test_axial_ignores_rotation_about_z():
    R1 = Rotation.from_euler("zyx", [40, 10, -70], degrees=True).as_matrix()
    assert rotation_error_deg(R1, R1 @ rot_z(1.234), "axial") == pytest.approx(0.0, abs=1e-5)
    assert rotation_error_deg(R1, R1 @ rot_z(1.234), "none") == pytest.approx(math.degrees(1.234), abs=1e-6)
    assert rotation_error_deg(R1, R1 @ rot_x(math.radians(12)), "axial") == pytest.approx(12.0, abs=1e-6)


def test_two_fold_treats_half_turn_as_zero():
    R1 = Rotation.from_euler("zyx", [5, 50, 20], degrees=True).as_matrix()
    assert rotation_error_deg(R1, R1 @ rot_z(math.pi), "two_fold") == pytest.approx(0.0, abs=1e-5)
    assert rotation_error_deg(R1, R1 @ rot_z(math.pi), "none") == pytest.approx(180.0, abs=1e-5)
    assert rotation_error_deg(R1, R1 @ rot_z(math.radians(100)), "two_fold") == pytest.approx(80.0, abs=1e-6)
    assert rotation_error_deg(R1, R1 @ rot_x(math.radians(7)), "two_fold") == pytest.approx(7.0, abs=1e-6)


def test_equal_rotations_give_zero_not_nan():
    rots = Rotation.random(200, random_state=3).as_matrix()
    # The clamp matters: some traces round above 3 (an unclamped acos would raise).
    assert any((np.trace(R.T @ R) - 1) / 2 > 1.0 for R in rots)
    for R in rots:
        for sym in ("none", "axial", "two_fold"):
            err = rotation_error_deg(R, R, sym)
            assert math.isfinite(err) and err < 1e-5


def test_rotation_error_rejects_unknown_symmetry():
    with pytest.raises(InputError, match="symmetry"):
        rotation_error_deg(np.eye(3), np.eye(3), "radial")


def test_translation_error_cm():
    assert translation_error_cm([0.1, 0.2, 0.5], [0.13, 0.24, 0.5]) == pytest.approx(5.0)
    with pytest.raises(InputError, match="t2"):
        translation_error_cm([0, 0, 0], [0, 0])


# ---------------------------------------------------------------------------------------------
# exact IoU
# ---------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(quaternions, quaternions, sizes, sizes, offsets)
def test_intersection_matches_scipy(q1, q2, s1, s2, dt):
    a = Box.make(rot_of(q1), [0.05, -0.02, 0.7], s1)
    b = Box.make(rot_of(q2), np.array([0.05, -0.02, 0.7]) + dt, s2)
    ref = scipy_intersection_volume(a, b)
    ours = intersection_volume(a, b)
    if ref is None:  # empty or paper-thin intersection
        assert ours <= 1e-4 * min(a.volume, b.volume)
    else:
        assert ours == pytest.approx(ref, rel=1e-6, abs=1e-12)
        assert box_iou(a, b) == pytest.approx(ref / (a.volume + b.volume - ref), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_intersection_matches_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    a = Box.make(Rotation.random(random_state=seed).as_matrix(), [0, 0, 0.8], rng.uniform(0.05, 0.2, 3))
    b = Box.make(Rotation.random(random_state=100 + seed).as_matrix(), [0.03, -0.02, 0.82],
                 rng.uniform(0.05, 0.2, 3))
    from transnet_infer.results import box_corners

    corners = np.vstack([box_corners(a.R, a.t, a.size), box_corners(b.R, b.t, b.size)])
    lo, hi = corners.min(0), corners.max(0)
    n = 400_000
    p = rng.uniform(lo, hi, size=(n, 3))
    in_a, in_b = inside(a, p), inside(b, p)
    v_bb = float(np.prod(hi - lo))
    for frac, exact in ((np.mean(in_a & in_b), intersection_volume(a, b)),
                        (np.mean(in_a | in_b), a.volume + b.volume - intersection_volume(a, b))):
        se = v_bb * math.sqrt(frac * (1 - frac) / n)
        assert abs(v_bb * frac - exact) <= 5 * se + 1e-12


def test_identical_boxes_give_one():
    for R in Rotation.random(10, random_state=1).as_matrix():
        box = Box.make(R, [0.1, 0.0, 0.6], [0.07, 0.07, 0.22])
        assert box_iou(box, box) == pytest.approx(1.0, abs=1e-12)


def test_disjoint_and_touching_give_zero():
    a = Box.make(np.eye(3), [0, 0, 1], [0.1, 0.1, 0.1])
    assert box_iou(a, Box.make(np.eye(3), [0.3, 0, 1], [0.1, 0.1, 0.1])) == 0.0
    # Sharing a face (and a face and an edge of a rotated box): zero volume, no error.
    assert box_iou(a, Box.make(np.eye(3), [0.1, 0, 1], [0.1, 0.1, 0.1])) == pytest.approx(0.0, abs=1e-12)
    edge = Box.make(rot_z(math.pi / 4), [0.05 + 0.05 * math.sqrt(2), 0, 1], [0.1, 0.1, 0.1])
    assert box_iou(a, edge) == pytest.approx(0.0, abs=1e-12)
    # Disjoint although their bounding spheres overlap.
    near = Box.make(rot_z(math.pi / 4), [0.05 + 0.05 * math.sqrt(2) + 0.001, 0.0, 1], [0.1, 0.1, 0.1])
    assert intersection_volume(a, near) == 0.0


def test_contained_gives_volume_ratio():
    big = Box.make(Rotation.random(random_state=5).as_matrix(), [0, 0.1, 0.9], [0.3, 0.25, 0.4])
    for R in Rotation.random(5, random_state=6).as_matrix():
        small = Box.make(R, big.t + [0.01, -0.01, 0.0], [0.05, 0.08, 0.1])
        assert box_iou(big, small) == pytest.approx(small.volume / big.volume, rel=1e-9)
        assert box_iou(small, big) == pytest.approx(small.volume / big.volume, rel=1e-9)


def test_coincident_faces_are_counted_once():
    # Same orientation, one face in common, one box inside the other: I = volume of the smaller.
    a = Box.make(np.eye(3), [0, 0, 1], [0.2, 0.2, 0.2])
    b = Box.make(np.eye(3), [0.05, 0, 1], [0.1, 0.2, 0.2])
    assert intersection_volume(a, b) == pytest.approx(b.volume, rel=1e-12)
    assert box_iou(a, Box.make(np.eye(3), [0.05, 0, 1], [0.2, 0.2, 0.2])) == pytest.approx(0.15 / 0.25)


def test_thin_and_flat_boxes():
    big = Box.make(rot_z(0.3), [0, 0, 1], [0.2, 0.2, 0.2])
    thin = Box.make(Rotation.from_euler("xy", [20, 10], degrees=True).as_matrix(), [0, 0, 1],
                    [0.05, 0.05, 1e-7])
    assert box_iou(big, thin) == pytest.approx(thin.volume / big.volume, rel=1e-6)
    flat = Box.make(np.eye(3), [0, 0, 1], [0.05, 0.05, 0.0])
    assert box_iou(big, flat) == 0.0
    assert box_iou(flat, flat) == 0.0


@settings(max_examples=40, deadline=None)
@given(quaternions, quaternions, quaternions, sizes, sizes, offsets, offsets)
def test_iou_symmetric_and_rigid_invariant(q1, q2, qm, s1, s2, dt, tm):
    a = Box.make(rot_of(q1), [0, 0, 0.7], s1)
    b = Box.make(rot_of(q2), np.array([0, 0, 0.7]) + dt, s2)
    iou = box_iou(a, b)
    assert box_iou(b, a) == pytest.approx(iou, abs=1e-9)
    M, m = rot_of(qm), np.array(tm)
    moved = box_iou(Box.make(M @ a.R, M @ a.t + m, s1), Box.make(M @ b.R, M @ b.t + m, s2))
    assert moved == pytest.approx(iou, abs=1e-9)
    assert 0.0 <= iou <= 1.0


def test_axial_max_over_twenty_rotations():
    gt = Box.make(Rotation.from_euler("xz", [30, 10], degrees=True).as_matrix(), [0, 0, 0.8],
                  [0.06, 0.10, 0.2])
    pred = Box(gt.R @ rot_z(math.radians(36)), gt.t, gt.size)
    assert iou_3d(gt, pred, "axial") == pytest.approx(1.0, abs=1e-9)
    assert iou_3d(gt, pred, "none") < 0.9
    assert iou_3d(gt, pred, "two_fold") == pytest.approx(iou_3d(gt, pred, "none"))
    assert iou_3d_nocs(gt, pred, "axial") == pytest.approx(1.0, abs=1e-9)
    assert iou_3d_nocs(gt, pred, "none") < 1.0


def test_box_validation_names_the_argument():
    with pytest.raises(InputError, match=r"pred\.R"):
        Box.make(np.diag([1.0, 1.0, 2.0]), [0, 0, 1], [1, 1, 1], name="pred")
    with pytest.raises(InputError, match=r"pred\.size"):
        Box.make(np.eye(3), [0, 0, 1], [1, -1, 1], name="pred")
    with pytest.raises(InputError, match=r"box\.t"):
        Box.make(np.eye(3), [0, np.nan, 1], [1, 1, 1])


# ---------------------------------------------------------------------------------------------
# NOCS-compatible IoU
# ---------------------------------------------------------------------------------------------


def test_nocs_iou_hand_computed():
    # Cube of side 0.2 at z = 1, the other shifted by 0.1 along x. Per corner (signs sx, sy, sz)
    # the legacy "max" is z = 1 + 0.1 sz and the "min" is min(x, y); only the corners with
    # (sx, sy) = (-, +) differ: interval length 1.2 / 1.0 for the first box, 1.1 / 0.9 for the
    # shifted one, which lies inside the first. IoU = (1.1 / 1.2) * (0.9 / 1.0) = 0.825.
    a = Box.make(np.eye(3), [0, 0, 1], [0.2, 0.2, 0.2])
    b = Box.make(np.eye(3), [0.1, 0, 1], [0.2, 0.2, 0.2])
    assert iou_3d_nocs(a, b) == pytest.approx(0.825, rel=1e-12)
    assert box_iou(a, b) == pytest.approx(1 / 3)


@settings(max_examples=30, deadline=None)
@given(quaternions, quaternions, sizes, sizes, offsets, st.booleans())
def test_nocs_iou_matches_written_out_formula(q1, q2, s1, s2, dt, axial):
    gt = Box.make(rot_of(q1), [0.1, -0.05, 0.8], s1)
    pred = Box.make(rot_of(q2), np.array([0.1, -0.05, 0.8]) + dt, s2)
    expected = nocs_reference(gt, pred, axial)
    assert iou_3d_nocs(gt, pred, "axial" if axial else "none") == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_nocs_iou_is_far_more_lenient_than_exact():
    # Perturbed ground truth of ClearPose-like objects: 4 deg about a random axis, 1.5 cm in a
    # random direction. The legacy IoU passes 3D75 almost always, the exact one almost never.
    rng = np.random.default_rng(7)
    dims = [(0.07, 0.07, 0.22), (0.08, 0.08, 0.10), (0.15, 0.15, 0.07), (0.12, 0.08, 0.06)]
    exact, legacy = [], []
    for n in range(80):
        R = Rotation.random(random_state=n).as_matrix()
        t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.0)])
        axis, step = rng.normal(size=3), rng.normal(size=3)
        Rp = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.radians(4)).as_matrix() @ R
        gt = Box.make(R, t, dims[n % 4])
        pred = Box.make(Rp, t + 0.015 * step / np.linalg.norm(step), dims[n % 4])
        exact.append(iou_3d(gt, pred))
        legacy.append(iou_3d_nocs(gt, pred))
    assert np.mean(np.array(legacy) >= 0.75) > 0.85
    assert np.mean(np.array(exact) >= 0.75) < 0.15


# ---------------------------------------------------------------------------------------------
# pose report
# ---------------------------------------------------------------------------------------------


def gt_records() -> list[PoseRecord]:
    rots = Rotation.random(6, random_state=11).as_matrix()
    cats = ["bottle", "bottle", "container", "tableware", "water_cup", "wine_cup"]
    return [
        PoseRecord.make(f"test/scene_{i % 2}/00000{i}", 40 + i, c, rots[i], [0.05 * i - 0.1, 0.02, 0.7],
                        [0.2, 0.2, 0.2])
        for i, c in enumerate(cats)
    ]


def test_perfect_predictions_score_100():
    gts = gt_records()
    rep = evaluate_poses(gts, [dict(g.__dict__) for g in gts])
    assert set(rep.per_category) == {"bottle", "container", "tableware", "water_cup", "wine_cup"}
    for d in [*rep.per_category.values(), rep.mean]:
        assert all(d[k] == 100.0 for k in METRIC_KEYS)
    assert rep.counts["bottle"] == 2 and rep.matched["bottle"] == 2
    assert rep.unmatched_predictions == 0
    # From the first non-zero threshold on (acos leaves ~1e-6 deg on equal rotations).
    assert np.all(rep.curves.mean["rotation"][1:] == 1.0) and np.all(rep.curves.mean["translation"][1:] == 1.0)
    assert np.all(rep.curves.mean["iou"][:-1] == 1.0) and np.all(rep.curves.mean["iou_nocs"][:-1] == 1.0)
    json.dumps(rep.to_dict())


def test_missing_prediction_is_failure_and_mean_is_over_categories():
    gts = [g for g in gt_records() if g.category in ("bottle", "tableware")]
    preds = [gts[0], gts[2]]  # the second bottle has no prediction
    extra = PoseRecord.make("test/scene_9/000000", 1, "bowl", np.eye(3), [0, 0, 1], [0.1, 0.1, 0.1])
    rep = evaluate_poses(gts, [*preds, extra])
    assert all(rep.per_category["bottle"][k] == 50.0 for k in METRIC_KEYS)
    assert all(rep.per_category["tableware"][k] == 100.0 for k in METRIC_KEYS)
    assert all(rep.mean[k] == 75.0 for k in METRIC_KEYS)
    assert rep.matched == {"bottle": 1, "tableware": 1}
    assert rep.unmatched_predictions == 1
    missing = next(e for e in rep.instances if not e.matched)
    assert missing.object_id == gts[1].object_id and math.isnan(missing.iou)
    assert json.loads(json.dumps(rep.to_dict()))["instances"][1]["iou"] is None


def test_known_perturbation_gives_hand_computed_figures():
    # Cubes of side 0.2 m; every prediction turned 7 deg about its own x axis and moved 3 cm
    # along it. Rotation error 7 deg and translation 3 cm for every symmetry; exact IoU
    # (L - d) S / (2 L^3 - (L - d) S) with S the square-overlap area, about 0.672.
    L, d, theta = 0.2, 0.03, math.radians(7)
    inter = (L - d) * square_overlap(L / 2, theta)
    iou_hand = inter / (2 * L**3 - inter)
    assert 0.5 < iou_hand < 0.75
    gts = gt_records()
    preds = [PoseRecord.make(g.frame, g.object_id, g.category, g.R @ rot_x(theta), g.t + d * g.R[:, 0], g.size)
             for g in gts]
    rep = evaluate_poses(gts, preds)
    for e, g, p in zip(rep.instances, gts, preds, strict=True):
        assert e.rotation_deg == pytest.approx(7.0, abs=1e-6)
        assert e.translation_cm == pytest.approx(3.0, abs=1e-9)
        if g.category in ("container", "tableware"):
            assert e.iou == pytest.approx(iou_hand, rel=1e-9)
        else:  # axial: the best of 20 turns, each measured with scipy
            ref = max(scipy_intersection_volume(g.box, p.box.rotated_about_z(2 * math.pi * k / 20))
                      for k in range(20))
            assert e.iou == pytest.approx(ref / (2 * L**3 - ref), rel=1e-6)
            assert e.iou < 0.75
        assert e.iou_nocs == pytest.approx(nocs_reference(g.box, p.box, g.category != "container"
                                                          and g.category != "tableware"), rel=1e-9)
    expected = {"3D25": 100, "3D50": 100, "3D75": 0, "5deg2cm": 0, "5deg5cm": 0, "10deg5cm": 100,
                "10deg10cm": 100, "5deg": 0, "10deg": 100, "2cm": 0, "5cm": 100, "10cm": 100}
    for key, val in expected.items():
        assert rep.mean[key] == val, key
    for key in ("3D25_nocs", "3D50_nocs", "3D75_nocs"):
        thr = int(key[2:4]) / 100
        for cat, table in rep.per_category.items():
            errs = [e for e in rep.instances if e.category == cat]
            assert table[key] == pytest.approx(100 * np.mean([e.iou_nocs >= thr for e in errs]))
    curves = rep.curves.mean
    assert curves["rotation"][6] == 0.0 and curves["rotation"][8] == 1.0   # 6 and 8 deg
    assert curves["translation"][11] == 0.0 and curves["translation"][13] == 1.0  # 2.75, 3.25 cm
    assert curves["iou"][67] == 1.0 and curves["iou"][75] == 0.0


def test_category_mismatch_duplicates_and_unknown_categories():
    gts = gt_records()
    wrong = PoseRecord.make(gts[0].frame, gts[0].object_id, "bowl", gts[0].R, gts[0].t, gts[0].size)
    rep = evaluate_poses(gts, [wrong, *gts[1:]])
    assert rep.category_mismatches == 1 and rep.per_category["bottle"]["3D50"] == 50.0
    with pytest.raises(InputError, match=r"ground_truth\[1\].*duplicate"):
        evaluate_poses([gts[0], gts[0]], [])
    with pytest.raises(InputError, match=r"predictions\[1\].*duplicate"):
        evaluate_poses(gts, [gts[0], gts[0]])
    beaker = PoseRecord.make("f", 1, "beaker", np.eye(3), [0, 0, 1], [0.1, 0.1, 0.1])
    with pytest.raises(InputError, match="beaker"):
        evaluate_poses([beaker], [])
    with pytest.raises(InputError, match=r"ground_truth\[0\].*size"):
        evaluate_poses([{"frame": "f", "object_id": 1, "category": "bowl", "R": np.eye(3), "t": [0, 0, 1]}], [])


def test_records_from_prediction_lines():
    lines = [
        {"frame": "a/b/000001", "objects": [{"object_id": 41, "category": "water_cup",
                                             "R": np.eye(3).tolist(), "t": [0, 0, 1], "size": [0.1, 0.1, 0.1],
                                             "score": 1.0}]},
        {"frame": "a/b/000002", "error": "depth unreadable", "objects": []},
    ]
    recs = records_from_predictions(lines)
    assert len(recs) == 1 and recs[0].object_id == 41 and recs[0].frame == "a/b/000001"
    with pytest.raises(InputError, match=r"predictions\[0\]\.objects\[0\]"):
        records_from_predictions([{"frame": "x", "objects": [{"object_id": 1}]}])


def test_format_pose_report():
    gts = gt_records()
    rep = evaluate_poses(gts, gts[:-1])
    text = format_pose_report(rep, keys=("3D50", "3D50_nocs", "5deg2cm"))
    lines = text.splitlines()
    assert lines[0].split("|")[1].strip() == "category" and "3D50_nocs" in lines[0]
    wine = next(ln for ln in lines if ln.startswith("| wine_cup"))
    assert [c.strip() for c in wine.split("|")[1:-1]] == ["wine_cup", "1", "0", "0.0", "0.0", "0.0"]
    mean = next(ln for ln in lines if ln.startswith("| mean"))
    assert mean.split("|")[4].strip() == "80.0"
    with pytest.raises(InputError, match="keys"):
        format_pose_report(rep, keys=("3D99",))


# ---------------------------------------------------------------------------------------------
# depth and normal metrics
# ---------------------------------------------------------------------------------------------


def depth_frames():
    rng = np.random.default_rng(0)
    frames = []
    for shape in ((6, 7), (3, 4)):
        gt = rng.uniform(0.3, 1.5, shape)
        gt[0, 0] = 0.0  # no ground truth: not scored
        gt[0, 1] = np.nan
        pred = gt * rng.uniform(0.85, 1.2, shape)
        pred[1, 1], pred[1, 2], pred[2, 0] = np.nan, -0.2, 0.0  # invalid predictions: errors
        mask = rng.uniform(size=shape) < 0.8
        mask[:3, :3] = True
        frames.append((pred.astype(np.float32), gt.astype(np.float32), mask))
    return frames


def test_depth_metrics_pooled_against_direct_float64():
    frames = depth_frames()
    acc = DepthAccumulator()
    rows = []
    for pred, gt, mask in frames:
        acc.add(pred, gt, mask)
        for p, d, m in zip(pred.ravel().astype(float), gt.ravel().astype(float), mask.ravel(), strict=True):
            if m and math.isfinite(d) and d > 0:
                rows.append((p if math.isfinite(p) and p > 0 else 0.0, d))
    res = acc.result()
    err = [abs(p - d) for p, d in rows]
    assert res.n_pixels == len(rows)
    assert res.rmse_m == pytest.approx(math.sqrt(sum(e * e for e in err) / len(err)), rel=1e-12)
    assert res.mae_m == pytest.approx(sum(err) / len(err), rel=1e-12)
    assert res.rel == pytest.approx(sum(e / d for e, (_, d) in zip(err, rows, strict=True)) / len(err), rel=1e-12)
    for thr, val in ((1.05, res.delta_105), (1.10, res.delta_110), (1.25, res.delta_125)):
        ok = sum(1 for p, d in rows if p > 0 and max(p / d, d / p) < thr)
        assert val == pytest.approx(100 * ok / len(rows))
    # Pooling is not the mean of per-frame figures (the frames have different pixel counts).
    per_frame = []
    for pred, gt, mask in frames:
        one = DepthAccumulator()
        one.add(pred, gt, mask)
        per_frame.append(one.result().rmse_m)
    assert abs(np.mean(per_frame) - res.rmse_m) > 1e-4


def test_depth_accumulator_errors_and_empty():
    acc = DepthAccumulator()
    assert acc.result().n_pixels == 0 and math.isnan(acc.result().rmse_m)
    with pytest.raises(InputError, match="pred"):
        acc.add(np.zeros((3, 3)), np.ones((3, 4)), np.ones((3, 4), bool))
    with pytest.raises(InputError, match="mask"):
        acc.add(np.zeros((3, 4)), np.ones((3, 4)), np.ones((4, 3), bool))
    acc.add(np.full((2, 2), np.inf), np.ones((2, 2)), np.ones((2, 2), bool))
    res = acc.result()
    assert (res.mae_m, res.rel, res.delta_125) == (1.0, 1.0, 0.0)


def test_normal_metrics_pooled_against_direct_float64():
    rng = np.random.default_rng(1)
    acc = NormalAccumulator()
    thetas = []
    per_frame = []
    for shape in ((5, 6), (2, 3)):
        gt = rng.normal(size=(*shape, 3))
        gt /= np.linalg.norm(gt, axis=2, keepdims=True)
        gt[0, 0] = 0.0  # no normal: not scored
        pred = gt * 2.0 + rng.normal(scale=0.4 if shape[0] == 5 else 1.5, size=(*shape, 3))
        pred[1, 1] = 0.0  # no prediction: pi / 2
        mask = np.ones(shape, bool)
        mask[-1, -1] = False
        acc.add(pred.astype(np.float32), gt.astype(np.float32), mask)
        one = NormalAccumulator()
        one.add(pred, gt, mask)
        per_frame.append(one.result().rmse_rad)
        for i in range(shape[0]):
            for j in range(shape[1]):
                g, p = gt[i, j].astype(np.float32).astype(float), pred[i, j].astype(np.float32).astype(float)
                if not mask[i, j] or not g.any():
                    continue
                if not p.any():
                    thetas.append(math.pi / 2)
                    continue
                c = p @ g / (np.linalg.norm(p) * np.linalg.norm(g))
                thetas.append(math.acos(min(1.0, max(-1.0, c))))
    res = acc.result()
    th = np.array(thetas)
    assert res.n_pixels == th.size
    assert res.rmse_rad == pytest.approx(math.sqrt(np.mean(th**2)), abs=1e-6)
    assert res.mae_rad == pytest.approx(np.mean(th), abs=1e-6)
    for deg, val in ((11.25, res.under_11_25), (22.5, res.under_22_5), (30, res.under_30)):
        assert val == pytest.approx(100 * np.mean(th < math.radians(deg)))
    assert abs(np.mean(per_frame) - res.rmse_rad) > 1e-3
    with pytest.raises(InputError, match="gt"):
        acc.add(np.zeros((2, 2, 3)), np.zeros((2, 2)), np.ones((2, 2), bool))


def test_format_pixel_metrics():
    d = DepthAccumulator()
    d.add(np.full((2, 2), 1.1), np.ones((2, 2)), np.ones((2, 2), bool))
    text = format_pixel_metrics(depth=d.result())
    assert "RMSE (m)" in text and "| 0.1000 |" in text and "normals" not in text
    with pytest.raises(InputError):
        format_pixel_metrics()
    labelled = format_pixel_metrics(depth={"raw": d.result(), "completed": d.result()}).splitlines()
    assert [row.split("|")[1].strip() for row in labelled[2:]] == ["raw", "completed"]


def test_accumulator_states_merge_to_the_pooled_metrics():
    """Per-frame states, serialised and merged, give the metrics computed over all pixels at once (float64)."""
    rng = np.random.default_rng(11)
    frames = []
    for _ in range(4):
        gt = rng.uniform(0.4, 1.5, (6, 7))
        pred = gt * rng.uniform(0.85, 1.15, gt.shape)
        mask = rng.random(gt.shape) < 0.6
        n_gt = rng.normal(size=(6, 7, 3))
        n_pred = n_gt + rng.normal(scale=0.3, size=n_gt.shape)
        frames.append((pred, gt, mask, n_pred, n_gt))
    depth, normals = DepthAccumulator(), NormalAccumulator()
    for pred, gt, mask, n_pred, n_gt in frames:
        d, n = DepthAccumulator(), NormalAccumulator()
        d.add(pred, gt, mask)
        n.add(n_pred, n_gt, mask)
        depth.merge(DepthAccumulator.from_state(json.loads(json.dumps(d.state()))))
        normals.merge(NormalAccumulator.from_state(json.loads(json.dumps(n.state()))))
    p = np.concatenate([f[0][f[2]] for f in frames])
    g = np.concatenate([f[1][f[2]] for f in frames])
    r = depth.result()
    assert r.n_pixels == p.size
    assert r.mae_m == pytest.approx(np.mean(np.abs(p - g)))
    assert r.rmse_m == pytest.approx(np.sqrt(np.mean((p - g) ** 2)))
    assert r.delta_110 == pytest.approx(100 * np.mean(np.maximum(p / g, g / p) < 1.10))
    a = np.concatenate([f[3][f[2]] for f in frames])
    b = np.concatenate([f[4][f[2]] for f in frames])
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    theta = np.arccos(np.clip(cos, -1, 1))
    assert normals.result().mae_rad == pytest.approx(theta.mean())
    assert normals.result().under_22_5 == pytest.approx(100 * np.mean(theta < np.radians(22.5)))
