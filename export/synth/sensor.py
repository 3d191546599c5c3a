"""Raw depth of a ToF / structured-light sensor looking at transparent objects.

Model (parameters drawn per frame within :data:`RANGES`, documented in docs/SYNTH.md):

- Glass pixels (label of a transparent object), away from its silhouette, fall into three
  classes in fixed proportions: *missing* (0), *surface* (the glass's own depth, noisier) and
  *behind* (the first non-glass surface along the straight pixel ray: the sensor sees through,
  refraction ignored). Classes come in blobs: ranks of a smoothed random field among the glass
  pixels decide them, so the proportions hold exactly per frame.
- Silhouette band (pixels within ``edge_px`` of a glass boundary, both sides): a fraction
  become flying pixels, a random blend of the near (glass) and far (behind) depth.
- Everything else: true depth plus Gaussian noise of sigma(d) = a + b d^2, a small fraction of
  blob-shaped dropouts, and invalid beyond ``max_range``.
- All valid values are quantised to 1 mm (the file unit).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

#: (low, high) of each parameter; a frame's parameters are uniform draws in these ranges.
RANGES: dict[str, tuple[float, float]] = {
    "noise_a": (0.0005, 0.0012),  # m, constant part of sigma
    "noise_b": (0.0002, 0.001),  # m per m^2, quadratic part of sigma
    "glass_missing": (0.10, 0.40),  # fraction of interior glass pixels with no return
    "glass_surface": (0.05, 0.20),  # fraction returning the glass surface itself
    "surface_noise_scale": (2.0, 4.0),  # sigma multiplier of surface returns
    "flying": (0.2, 0.6),  # fraction of silhouette-band pixels that fly
    "background_missing": (0.0, 0.01),  # fraction of other pixels dropped (blobs)
    "blob_px": (1.0, 4.0),  # smoothing sigma of the class fields at 640 px width
}
MAX_RANGE = 4.0  # m; farther returns are invalid
EDGE_PX = 1  # silhouette band half-width (pixels)
QUANTUM = 0.001  # m


@dataclass(frozen=True)
class SensorParams:
    """One frame's sensor parameters (see :data:`RANGES`)."""

    noise_a: float
    noise_b: float
    glass_missing: float
    glass_surface: float
    surface_noise_scale: float
    flying: float
    background_missing: float
    blob_px: float

    def sigma(self, depth: np.ndarray) -> np.ndarray:
        """Noise standard deviation (m) at depth (m)."""
        return self.noise_a + self.noise_b * depth**2


def sample_params(rng: np.random.Generator) -> SensorParams:
    """Uniform draw of every parameter in its :data:`RANGES` interval."""
    return SensorParams(**{f.name: float(rng.uniform(*RANGES[f.name])) for f in fields(SensorParams)})


def _field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Smoothed white noise: neighbouring pixels share classes (blobs, not salt and pepper)."""
    return cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), sigma_px)


def _rank(values: np.ndarray) -> np.ndarray:
    """Ranks scaled to [0, 1): the fraction of values below each one."""
    r = np.empty(len(values))
    r[np.argsort(values, kind="stable")] = np.arange(len(values))
    return r / max(len(values), 1)


def silhouette_band(glass: np.ndarray, label: np.ndarray, width: int = EDGE_PX) -> np.ndarray:
    """Pixels within ``width`` of a boundary between a glass object and anything else."""
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    lab = label.astype(np.float32)
    edge = (cv2.dilate(lab, k) != cv2.erode(lab, k)).astype(np.uint8)
    near_glass = cv2.dilate(glass.astype(np.uint8), k) > 0
    return (edge > 0) & near_glass


@dataclass(frozen=True)
class RawDepth:
    """Simulated raw depth (m, quantised, 0 = missing) and the class map that produced it."""

    depth: np.ndarray
    glass_class: np.ndarray  # int8: -1 not glass interior, 0 missing, 1 surface, 2 behind
    flying: np.ndarray  # bool, pixels that received a blended depth


def simulate(depth_true: np.ndarray, depth_behind: np.ndarray, label: np.ndarray, glass_ids: frozenset[int],
             params: SensorParams, rng: np.random.Generator) -> RawDepth:
    """Raw sensor depth of one frame.

    Parameters
    ----------
    depth_true : (H, W) first-surface z-depth (m), 0 where nothing was hit.
    depth_behind : (H, W) z-depth of the first non-glass surface along the ray (m).
    label : (H, W) int labels; ``glass_ids`` are the transparent objects among them.
    params : SensorParams
    rng : numpy.random.Generator

    Returns
    -------
    RawDepth
    """
    H, W = depth_true.shape
    scale = W / 640.0
    glass = np.isin(label, list(glass_ids)) & (depth_true > 0)
    band = silhouette_band(glass, label)
    interior = glass & ~band
    out = depth_true + rng.normal(0.0, 1.0, (H, W)) * params.sigma(depth_true)

    cls = np.full((H, W), -1, np.int8)
    rank = _rank(_field(rng, (H, W), max(params.blob_px * scale, 0.5))[interior])
    c = np.where(rank < params.glass_missing, 0, np.where(rank < params.glass_missing + params.glass_surface, 1, 2))
    cls[interior] = c
    d_behind = depth_behind[interior]
    surf = depth_true[interior]
    noise = rng.normal(0.0, 1.0, interior.sum())
    out[interior] = np.select(
        [c == 0, c == 1],
        [0.0, surf + noise * params.sigma(surf) * params.surface_noise_scale],
        np.where(d_behind > 0, d_behind + noise * params.sigma(d_behind), 0.0))

    fly = band & (rng.random((H, W)) < params.flying)
    if fly.any():
        # near = the glass depth, far = what lies behind it, read in a 3x3 neighbourhood
        k = np.ones((3, 3), np.uint8)
        near = cv2.erode(np.where(depth_true > 0, depth_true, np.inf).astype(np.float32), k)
        far = cv2.dilate(np.where(glass, depth_behind, depth_true).astype(np.float32), k)
        w = rng.random(fly.sum())
        out[fly] = near[fly] * (1 - w) + far[fly] * w

    other = ~glass & ~band
    drop = other & (_rank(_field(rng, (H, W), max(params.blob_px * scale, 0.5)).ravel()).reshape(H, W)
                    < params.background_missing)
    out[drop] = 0.0
    out[(depth_true <= 0) | (out > MAX_RANGE) | (out < 0)] = 0.0
    out = np.round(out / QUANTUM) * QUANTUM
    return RawDepth(out.astype(np.float32), cls, fly)
