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
from .camera import backproject, pixel_rays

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


def _gather(rgb, depth, normals, u, v, K, flat):
    """Features and xyz of flat indices into (M, ...) arrays; result shapes flat.shape + (10|3,)."""
    d = depth[flat]
    uu = u[flat]
    vv = v[flat]
    rays = pixel_rays(K, uu, vv)
    n = normals[flat].astype(np.float64)
    # docs/SPEC.md §1.6 orients normals toward the camera (n . ray <= 0); the normal network only learns
    # that, so a normal it returns facing away is flipped rather than passed on.
    n = np.where((n * rays).sum(axis=-1, keepdims=True) > 0, -n, n)
    features = np.concatenate(
        [
            rgb[flat].astype(np.float32) / np.float32(255.0),
            d[..., None].astype(np.float32),
            n.astype(np.float32),
            rays.astype(np.float32),
        ],
        axis=-1,
    )
    return features, backproject(K, uu, vv, d.astype(np.float64))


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
    flat = (np.asarray(a).reshape(-1, *np.shape(a)[2:]) for a in (rgb_patch, depth_patch, normals, u, v))
    return _gather(*flat, K, np.asarray(idx))


def translation_prior(xyz) -> np.ndarray:
    """Translation prior t0: the centroid of the sampled points, (..., n, 3) -> (..., 3)."""
    return np.asarray(xyz, dtype=np.float64).mean(axis=-2)
