"""The generalized point cloud of stage 2 (docs/ARCHITECTURE.md, "Point cloud").

N pixels are drawn among the patch pixels inside the mask with completed depth > 0 (without
replacement unless fewer than N exist), from ``np.random.default_rng([seed, key])`` made inside
the call, so equal inputs give equal samples whatever else runs. Each sample gives the features
``r, g, b`` (/255), ``depth`` (m), ``nx, ny, nz``, ``rx, ry, rz`` (unit pixel ray), in this order
(manifest ``point_features``), and its back-projection ``xyz = depth * K^-1 [u, v, 1]``.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .camera import rays_and_points

POINT_FEATURES = ("r", "g", "b", "depth", "nx", "ny", "nz", "rx", "ry", "rz")


def sample_indices(valid, n: int, seed: int, key: int) -> np.ndarray:
    """Draw n flat pixel indices among the valid ones, reproducibly.

    n and seed are used as given: the Estimator has checked them (``transnet_infer.inputs``).

    Parameters
    ----------
    valid : array_like of bool, e.g. (P, P)
        Pixels that may be drawn: inside the mask, with a finite completed depth > 0.
    n : int
        Number of samples (>= 1).
    seed : int
        Run seed (>= 0).
    key : int
        Instance key (>= 0): the object id, or the index in a mask stack.

    Returns
    -------
    numpy.ndarray, (n,), int64
        Flat indices into ``valid``. Distinct when there are at least n valid pixels; otherwise
        every valid pixel appears at least once and the rest are drawn with replacement.

    Raises
    ------
    InputError
        If no pixel is valid.
    """
    rng = np.random.default_rng([seed, key])
    candidates = np.flatnonzero(np.asarray(valid, dtype=bool))
    if candidates.size == 0:
        raise InputError("mask", "no pixel inside the mask has a valid depth to sample")
    if candidates.size >= n:
        return rng.choice(candidates, size=n, replace=False).astype(np.int64)
    extra = rng.choice(candidates, size=n - candidates.size, replace=True)
    return rng.permutation(np.concatenate([candidates, extra])).astype(np.int64)


def _features(rgb, depth, normals, u, v, K):
    """Features (S + (10,)) and xyz (S + (3,)) of sampled pixels, each argument of shape S (+ (3,)).

    rgb uint8, depth metres, normals, and the image coordinates (u, v) of the pixel centres.
    """
    rays, xyz = rays_and_points(K, u, v, np.asarray(depth, dtype=np.float64))
    n = normals.astype(np.float64)
    # docs/SPEC.md §1.6 orients normals toward the camera (n . ray <= 0); the normal network only learns
    # that, so a normal it returns facing away is flipped rather than passed on.
    n = np.where((n * rays).sum(axis=-1, keepdims=True) > 0, -n, n)
    features = np.empty(np.shape(depth) + (len(POINT_FEATURES),), np.float32)
    np.divide(rgb, np.float32(255.0), out=features[..., 0:3], dtype=np.float32)
    features[..., 3] = depth
    features[..., 4:7] = n
    features[..., 7:10] = rays
    return features, xyz


def point_cloud(rgb_patch, depth_patch, normals, u, v, K, idx) -> tuple[np.ndarray, np.ndarray]:
    """Generalized point cloud of one patch at the given pixel indices.

    The arrays are used as given (the Estimator builds them from checked inputs; so does
    ``export/train/stage2.py``): shapes and indices are not re-checked.

    Parameters
    ----------
    rgb_patch : array_like, (P, P, 3), uint8
    depth_patch : array_like, (P, P)
        Completed depth, metres.
    normals : array_like, (P, P, 3)
        Unit normals, camera frame (channels last). A normal facing away from the camera
        (n . ray > 0) is flipped in the features.
    u, v : array_like, (P, P)
        Image coordinates of the patch pixel centres (``CropBox.patch_pixel_centres``).
    K : array_like, (3, 3)
        Intrinsics.
    idx : array_like of int, (n,)
        Flat indices into the patch (:func:`sample_indices`).

    Returns
    -------
    features : numpy.ndarray, (n, 10), float32
        ``r, g, b, depth, nx, ny, nz, rx, ry, rz``.
    xyz : numpy.ndarray, (n, 3), float64
        Back-projected points, camera frame, metres.
    """
    idx = np.asarray(idx)
    rgb, depth, normals, u, v = (np.asarray(a).reshape(-1, *np.shape(a)[2:])[idx]
                                 for a in (rgb_patch, depth_patch, normals, u, v))
    return _features(rgb, depth, normals, u, v, K)


def point_clouds(rgb, depth, normals, patches, boxes, K, idx) -> tuple[np.ndarray, np.ndarray]:
    """The point clouds of several patches of a batch at once; each equals :func:`point_cloud`'s.

    Only the sampled pixels are read, and their image coordinates are computed from the boxes,
    without the (P, P) grids of pixel centres: per point the same float64 operations as
    ``CropBox.patch_pixel_centres``, so the clouds are those of :func:`point_cloud` bit for bit.

    Parameters
    ----------
    rgb : array_like, (B, P, P, 3), uint8
    depth : array_like, (B, P, P)
        Completed depth, metres.
    normals : array_like, (B, P, P, 3)
        Unit normals, camera frame (channels last; a view of another layout is not copied).
    patches : array_like of int, (m,)
        The patch of the batch each cloud is drawn from.
    boxes : sequence of m CropBox
        Their crop boxes.
    K : array_like, (3, 3)
        Intrinsics.
    idx : array_like of int, (m, n)
        Flat indices into each cloud's patch (:func:`sample_indices`).

    Returns
    -------
    features : numpy.ndarray, (m, n, 10), float32
    xyz : numpy.ndarray, (m, n, 3), float64
    """
    rows, cols = np.divmod(np.asarray(idx), np.shape(depth)[-1])
    uv = [box.to_image(i, j) for box, i, j in zip(boxes, rows, cols, strict=True)]
    at = (np.asarray(patches)[:, None], rows, cols)
    u, v = np.stack([u for u, _ in uv]), np.stack([v for _, v in uv])
    return _features(np.asarray(rgb)[at], np.asarray(depth)[at], np.asarray(normals)[at], u, v, K)


def translation_prior(xyz) -> np.ndarray:
    """Translation prior t0: the centroid of the sampled points, (..., n, 3) -> (..., 3)."""
    return np.asarray(xyz, dtype=np.float64).mean(axis=-2)
