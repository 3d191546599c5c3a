"""The generalized point cloud of stage 2 (docs/ARCHITECTURE.md, "Point cloud").

N pixels are drawn among the patch pixels inside the mask with completed depth > 0 (without
replacement unless fewer than N exist), from ``np.random.default_rng([seed, key])`` made inside
the call, so equal inputs give equal samples whatever else runs. Each sample gives the features
``r, g, b`` (/255), ``depth`` (m), ``nx, ny, nz``, ``rx, ry, rz`` (unit pixel ray), in this order
(manifest ``point_features``), and its back-projection ``xyz = depth * K^-1 [u, v, 1]``.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .camera import backproject, pixel_rays

POINT_FEATURES = ("r", "g", "b", "depth", "nx", "ny", "nz", "rx", "ry", "rz")


def _non_negative_int(value, argument: str) -> int:
    try:
        i = operator.index(value)
    except TypeError:
        raise InputError(argument, f"must be an integer, got {value!r}") from None
    if i < 0:
        raise InputError(argument, f"must be >= 0, got {i}")
    return i


def valid_pixels(mask_patch, depth_patch) -> np.ndarray:
    """Pixels that may be sampled: inside the mask with finite completed depth > 0."""
    m = np.asarray(mask_patch, dtype=bool)
    d = np.asarray(depth_patch)
    if m.shape != d.shape:
        raise InputError("mask", f"patch shape {m.shape} differs from the depth patch's {d.shape}")
    return m & np.isfinite(d) & (d > 0)


def sample_indices(valid, n: int, seed: int, key: int) -> np.ndarray:
    """Draw n flat pixel indices among the valid ones, reproducibly.

    Parameters
    ----------
    valid : array_like of bool, e.g. (P, P)
        Pixels that may be drawn (see :func:`valid_pixels`).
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
        If no pixel is valid, or n, seed or key are not non-negative integers (n >= 1).
    """
    n = _non_negative_int(n, "n")
    if n == 0:
        raise InputError("n", "must be >= 1")
    rng = np.random.default_rng([_non_negative_int(seed, "seed"), _non_negative_int(key, "key")])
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
    # SPEC 1 orients normals toward the camera (n . ray <= 0); the normal network only learns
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


def _check_patch_arrays(rgb, depth, normals, u, v, lead: tuple[int, ...]):
    """Check shapes (lead + (P, P) [+ (3,)]) and return the arrays flattened over pixels."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    normals = np.asarray(normals)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if depth.ndim != len(lead) + 2 or depth.shape[: len(lead)] != lead:
        raise InputError("depth", f"patch must have shape {lead + ('P', 'P')}, got {depth.shape}")
    shape = depth.shape
    if rgb.dtype != np.uint8 or rgb.shape != shape + (3,):
        raise InputError("rgb", f"patch must be {shape + (3,)} uint8, got {rgb.shape} {rgb.dtype}")
    if normals.shape != shape + (3,):
        raise InputError("normals", f"must have shape {shape + (3,)} (channels last), got {normals.shape}")
    if u.shape != shape or v.shape != shape:
        raise InputError("u, v", f"must have shape {shape}, got {u.shape} and {v.shape}")
    return rgb.reshape(-1, 3), depth.reshape(-1), normals.reshape(-1, 3), u.reshape(-1), v.reshape(-1)


def point_cloud(rgb_patch, depth_patch, normals, u, v, K, idx) -> tuple[np.ndarray, np.ndarray]:
    """Generalized point cloud of one patch at the given pixel indices.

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
    flat_arrays = _check_patch_arrays(rgb_patch, depth_patch, normals, u, v, ())
    idx = np.asarray(idx)
    size = flat_arrays[1].size
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or np.any((idx < 0) | (idx >= size)):
        raise InputError("idx", f"must be a 1-D array of integers in [0, {size}), got {idx!r}")
    return _gather(*flat_arrays, K, idx)


def translation_prior(xyz) -> np.ndarray:
    """Translation prior t0: the centroid of the sampled points, (..., n, 3) -> (..., 3)."""
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3 or p.shape[-2] == 0:
        raise InputError("xyz", f"must have shape (..., n >= 1, 3), got {p.shape}")
    return p.mean(axis=-2)


@dataclass(frozen=True)
class PointClouds:
    """Stage-2 inputs of a batch of instances.

    Attributes
    ----------
    features : numpy.ndarray, (B, n, 10), float32
        Generalized point cloud, :data:`POINT_FEATURES` order.
    xyz : numpy.ndarray, (B, n, 3), float64
        Back-projected points, camera frame, metres.
    t0 : numpy.ndarray, (B, 3), float64
        Translation priors (centroids of xyz).
    indices : numpy.ndarray, (B, n), int64
        Flat patch pixel index of every point.
    """

    features: np.ndarray
    xyz: np.ndarray
    t0: np.ndarray
    indices: np.ndarray

    def centred_xyz(self) -> np.ndarray:
        """The stage-2 ``xyz`` input: xyz - t0, (B, n, 3) float32."""
        return (self.xyz - self.t0[:, None, :]).astype(np.float32)


def batch_point_clouds(
    rgb_patches, depth_patches, normals, mask_patches, u, v, K, n: int, seed: int, keys
) -> PointClouds:
    """Sample and build the point clouds of B instances of one frame.

    Parameters
    ----------
    rgb_patches : array_like, (B, P, P, 3), uint8
    depth_patches : array_like, (B, P, P)
        Completed depth, metres.
    normals : array_like, (B, P, P, 3)
        Unit normals, channels last (stage 1 gives (B, 3, P, P): transpose it first).
    mask_patches : array_like, (B, P, P) bool
    u, v : array_like, (B, P, P)
        Image coordinates of every patch's pixel centres.
    K : array_like, (3, 3)
        Intrinsics of the frame.
    n : int
        Points per instance.
    seed : int
        Run seed.
    keys : sequence of B ints
        Instance keys (object ids), one sampling stream per instance.

    Returns
    -------
    PointClouds

    Raises
    ------
    InputError
        On shape errors, or ``mask_patches[b]`` when instance b has no pixel to sample (check
        :func:`valid_pixels` beforehand to skip such instances instead).
    """
    n = _non_negative_int(n, "n")
    depth = np.asarray(depth_patches)
    if depth.ndim != 3:
        raise InputError("depth", f"patches must be (B, P, P), got shape {depth.shape}")
    b = depth.shape[0]
    keys = list(keys)
    if len(keys) != b:
        raise InputError("keys", f"need one key per instance ({b}), got {len(keys)}")
    flat_arrays = _check_patch_arrays(rgb_patches, depth, normals, u, v, (b,))
    masks = np.asarray(mask_patches, dtype=bool)
    if masks.shape != depth.shape:
        raise InputError("mask_patches", f"must have shape {depth.shape}, got {masks.shape}")
    valid = valid_pixels(masks, depth)
    pixels = depth[0].size if b else 0
    rows = []
    for i in range(b):
        try:
            rows.append(sample_indices(valid[i], n, seed, keys[i]))
        except InputError as exc:
            argument = f"mask_patches[{i}]" if exc.argument == "mask" else exc.argument
            raise InputError(argument, exc.problem) from None
    indices = np.stack(rows) if rows else np.zeros((0, n), dtype=np.int64)
    offsets = (np.arange(b, dtype=np.int64) * pixels)[:, None]
    features, xyz = _gather(*flat_arrays, K, indices + offsets)
    return PointClouds(features=features, xyz=xyz, t0=translation_prior(xyz), indices=indices)
