"""The plane an instance stands on, from the raw depth around its mask (docs/ARCHITECTURE.md,
"Support plane").

Glass defeats the depth sensor, the table it stands on does not: around a transparent object the
raw depth sees the supporting surface well. Its normal is the object's z (docs/SPEC.md §1.4: up)
whenever the object stands upright, which stage 2's z only approximates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .crop import mask_bounds

# The ring around the mask whose raw depth is fitted: out to RING_SCALE x the mask's larger pixel
# extent (at least MIN_RING_PX), less GAP_PX next to the mask, where depth edges and the object's
# own rim sit.
RING_SCALE = 0.5
MIN_RING_PX = 8
GAP_PX = 3
# The window is read at every step-th pixel, step = larger extent // WINDOW_PX (at least 1); at most
# MAX_POINTS ring pixels are fitted (drawn reproducibly), by ITERATIONS random triples.
WINDOW_PX = 24
MAX_POINTS = 1000
ITERATIONS = 64
MIN_POINTS = 50
# A plane holds a point within max(TOLERANCE_M, TOLERANCE_REL x mean depth); the best plane must
# hold MIN_INLIERS of the ring.
TOLERANCE_M = 0.003
TOLERANCE_REL = 0.004
MIN_INLIERS = 0.5
# Resting an estimate on its plane moves it along its camera ray; where that ray meets the plane
# at a grazing angle (|cos| to the normal below MIN_RAY_COS) an error of the plane moves it far,
# and a move longer than MAX_SHIFT_M means the plane is not the one it stands on. (How far the
# Estimator moves a centre toward its rested point is the category's ``rest_weight``, in the
# manifest.)
MIN_RAY_COS = 0.2
MAX_SHIFT_M = 0.05


@dataclass(frozen=True)
class Plane:
    """The points p with ``normal @ p == offset`` (camera frame, metres); ``normal`` is a unit
    vector pointing toward the camera, so points above the surface have ``normal @ p > offset``."""

    normal: np.ndarray
    offset: float


def support_plane(depth: np.ndarray, K: np.ndarray, mask: np.ndarray, seed: int, key: int) -> Plane | None:
    """The dominant plane in the raw depth around an instance, its normal toward the camera.

    Parameters
    ----------
    depth : numpy.ndarray, (H, W), float32
        Raw depth in metres, 0 where invalid (as ``inputs.check_depth`` leaves it).
    K : numpy.ndarray, (3, 3)
        Intrinsics.
    mask : numpy.ndarray, (H, W), bool
        The instance's mask (not empty).
    seed, key : int
        The run seed and the instance key: the pixels and triples drawn depend on these alone.

    Returns
    -------
    Plane or None
        The least-squares plane through the inliers of the best of ``ITERATIONS`` planes through
        random triples of ring points (its normal float64, oriented toward the camera); None
        when the ring has fewer than ``MIN_POINTS`` valid depths or no plane holds
        ``MIN_INLIERS`` of them.
    """
    v0, v1, u0, u1 = mask_bounds(mask)
    side = max(u1 - u0 + 1, v1 - v0 + 1)
    r = max(MIN_RING_PX, round(RING_SCALE * side))
    h, w = mask.shape
    a0, a1, b0, b1 = max(0, v0 - r), min(h, v1 + r + 1), max(0, u0 - r), min(w, u1 + r + 1)
    # Every step-th pixel: a plane needs no more, and a large object's ring stays a few thousand.
    step = max(1, side // WINDOW_PX)
    m = mask[a0:a1:step, b0:b1:step].astype(np.uint8)
    k_out, k_in = 2 * -(-r // step) + 1, 2 * -(-GAP_PX // step) + 1
    outer = cv2.dilate(m, np.ones((k_out, k_out), np.uint8))
    inner = cv2.dilate(m, np.ones((k_in, k_in), np.uint8))
    d = depth[a0:a1:step, b0:b1:step]
    vv, uu = np.nonzero((outer > inner) & (d > 0))
    if len(vv) < MIN_POINTS:
        return None
    rng = np.random.default_rng([seed, key, 0x5B9])
    if len(vv) > MAX_POINTS:
        pick = rng.choice(len(vv), MAX_POINTS, replace=False)
        vv, uu = vv[pick], uu[pick]
    z = d[vv, uu].astype(np.float64)
    K = np.asarray(K, dtype=np.float64)
    p = np.stack([(uu * step + b0 - K[0, 2]) / K[0, 0] * z, (vv * step + a0 - K[1, 2]) / K[1, 1] * z, z], axis=1)
    tol = max(TOLERANCE_M, TOLERANCE_REL * float(z.mean()))
    tri = p[rng.integers(0, len(p), (ITERATIONS, 3))]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.stack([e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1], e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2],
                  e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]], axis=1)
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    n = n[ok] / length[ok, None]
    held = np.abs(p @ n.T - np.einsum("ij,ij->i", n, tri[ok, 0])) < tol
    best = held[:, int(np.argmax(held.sum(axis=0)))]
    if best.sum() < MIN_INLIERS * len(p):
        return None
    q = p[best]
    c = q.mean(axis=0)
    normal = np.linalg.eigh((q - c).T @ (q - c))[1][:, 0]
    if normal @ c > 0:
        normal = -normal
    return Plane(normal, float(normal @ c))


def rest_on(t: np.ndarray, height: float, plane: Plane, min_cos: float = MIN_RAY_COS) -> np.ndarray | None:
    """The point of t's camera ray at ``height / 2`` above ``plane``: an upright box's centre
    when its bottom face lies on the plane.

    Parameters
    ----------
    t : numpy.ndarray, (3,)
        Estimated centre, camera frame, metres (z > 0).
    height : float
        The box's extent along the plane's normal, metres.
    plane : Plane
    min_cos : float
        The smallest |cos| between the ray and the normal that is answered.

    Returns
    -------
    numpy.ndarray, (3,), float64, or None
        ``s * t`` with ``normal @ (s * t) == offset + height / 2``; None where the ray meets the
        plane at a grazing angle or the point would not lie in front of the camera.
    """
    t = np.asarray(t, dtype=np.float64)
    length = float(np.linalg.norm(t))
    cos = float(plane.normal @ t) / length if length > 0 else 0.0
    if abs(cos) < min_cos:
        return None
    scale = (plane.offset + height / 2) / (cos * length)
    return scale * t if scale > 0 else None
