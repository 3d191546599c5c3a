"""Drawing: boxes land where the corners project, and degenerate poses do not crash."""

import cv2
import numpy as np

from transnet_infer.draw import BOX_EDGES, CATEGORY_COLOURS, draw_estimates
from transnet_infer.geometry import project
from transnet_infer.results import InstanceEstimate


def project_points(K, P):
    return np.stack(project(K, P), axis=-1)


K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def _instance(t, category="bottle", R=None, size=(0.1, 0.1, 0.2)):
    return InstanceEstimate.make(1, category, np.eye(3) if R is None else R, t, size, 1.0, 0.5, 0.5)


def test_box_has_twelve_edges_each_along_one_axis():
    assert len(BOX_EDGES) == 12
    assert all(bin(a ^ b).count("1") == 1 for a, b in BOX_EDGES)


def test_projection_matches_cv2():
    rng = np.random.default_rng(0)
    P = rng.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 1.5], (20, 3))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, None)
    assert np.allclose(project_points(K, P), ref[:, 0], atol=1e-9)


def test_corners_are_drawn_in_the_category_colour():
    img = np.zeros((240, 320, 3), np.uint8)
    e = _instance((0.02, -0.01, 0.8))
    out = draw_estimates(img, K, [e], legend=False)
    uv = project_points(K, e.corners)
    colour = np.array(CATEGORY_COLOURS[1])
    for u, v in uv:
        patch = out[int(round(v)) - 2 : int(round(v)) + 3, int(round(u)) - 2 : int(round(u)) + 3].reshape(-1, 3)
        assert np.any(np.all(np.abs(patch.astype(int) - colour) < 60, axis=1)), (u, v)
    assert img.sum() == 0  # the input is not drawn on


def test_box_behind_camera_and_legend_do_not_crash():
    img = np.zeros((40, 50, 3), np.uint8)
    out = draw_estimates(img, K, [_instance((0, 0, -1.0)), _instance((0, 0, 0.05), "wine_cup")])
    assert out.shape == img.shape and out.dtype == np.uint8
