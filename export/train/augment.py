"""Training augmentations standing in for what the deployed pipeline meets (docs/TRAINING.md).

- colour jitter (brightness, contrast, saturation, hue) on the RGB patch;
- mask noise (erosion, dilation, holes), as an instance segmenter's masks have, applied to the
  mask that places the crop and from which points are sampled, never to the loss mask;
- crop jitter: the ``jitter`` argument of ``transnet_infer.pipeline.crop.box_from_mask``;
- raw-depth dropout: extra elliptic holes in the sensor depth;
- image degradation: Gaussian blur and pixel noise, so that patches upsampled from low-resolution
  renders and sharp, noisy camera images look alike to the networks.

Every function draws only from the ``numpy.random.Generator`` it is given, in a fixed order, so
an augmented sample is a pure function of its generator's seed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from transnet_infer.errors import InputError

# YIQ: Y is luma, (I, Q) the chroma plane that a hue shift rotates.
_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ).astype(np.float32)
_LUMA = _RGB_TO_YIQ[0]


@dataclass(frozen=True)
class AugmentConfig:
    """Strengths of the augmentations; 0 turns one off (``AugmentConfig.off()`` turns all off).

    Attributes
    ----------
    brightness, contrast, saturation : float
        Factors are drawn uniformly from ``[1 - x, 1 + x]``.
    hue : float
        Rotation of the chroma plane, uniform in ``[-hue, hue]`` turns (0.5 = half the circle).
    mask_noise : float
        Probability that the crop/sampling mask is perturbed at all.
    mask_erode_px, mask_dilate_px : int
        Largest erosion and dilation radius (pixels); one of the two (or neither) is applied.
    mask_holes : int
        Largest number of elliptic holes punched into the mask.
    hole_radius : float
        Largest hole radius, as a fraction of the mask's larger bounding-box side.
    crop_shift : float
        Crop-centre jitter, uniform in ``[-x, x]`` times the box side, per axis.
    crop_scale : float
        Crop-side jitter, factor uniform in ``[1 - x, 1 + x]``.
    depth_dropout : float
        Probability of punching extra holes into the raw depth.
    depth_holes : int
        Largest number of such holes.
    blur : float
        Probability of a Gaussian blur of the RGB patch.
    blur_sigma : float
        Largest blur sigma, pixels of the patch.
    pixel_noise : float
        Largest standard deviation of additive Gaussian pixel noise, in units of 255.
    """

    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    hue: float = 0.03
    mask_noise: float = 0.8
    mask_erode_px: int = 2
    mask_dilate_px: int = 2
    mask_holes: int = 2
    hole_radius: float = 0.12
    crop_shift: float = 0.05
    crop_scale: float = 0.1
    depth_dropout: float = 0.3
    depth_holes: int = 3
    blur: float = 0.3
    blur_sigma: float = 1.5
    pixel_noise: float = 4.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"augment.{f.name}", f"must be finite and >= 0, got {value!r}")
        for name in ("brightness", "contrast", "saturation", "crop_scale"):
            if getattr(self, name) >= 1:
                raise InputError(f"augment.{name}", f"must be < 1 (factors 1 - x stay > 0), got {getattr(self, name)}")
        for name in ("mask_noise", "depth_dropout", "blur"):
            if getattr(self, name) > 1:
                raise InputError(f"augment.{name}", f"is a probability, got {getattr(self, name)}")

    @classmethod
    def off(cls) -> AugmentConfig:
        """No augmentation at all (evaluation patches, overfitting checks)."""
        return cls(**{f.name: 0 for f in fields(cls)})


def color_jitter(rgb: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast, saturation and hue of a uint8 RGB image.

    Parameters
    ----------
    rgb : (..., 3) uint8
    cfg : AugmentConfig
    rng : numpy.random.Generator
        Exactly four uniforms are drawn, whatever the strengths.

    Returns
    -------
    (..., 3) uint8
        Same shape; values rounded and clipped to [0, 255].
    """
    if rgb.dtype != np.uint8 or rgb.shape[-1:] != (3,):
        raise InputError("rgb", f"must be (..., 3) uint8, got {rgb.shape} {rgb.dtype}")
    u = rng.uniform(-1.0, 1.0, size=4).astype(np.float32)
    if cfg.brightness == cfg.contrast == cfg.saturation == cfg.hue == 0:
        return rgb.copy()
    x = rgb.astype(np.float32) / np.float32(255.0)
    x = x * (1 + cfg.brightness * u[0])
    # Contrast about the image's mean luma, saturation about each pixel's luma.
    mean_luma = (x @ _LUMA).mean()
    x = mean_luma + (x - mean_luma) * (1 + cfg.contrast * u[1])
    luma = (x @ _LUMA)[..., None]
    x = luma + (x - luma) * (1 + cfg.saturation * u[2])
    angle = np.float32(2 * np.pi * cfg.hue) * u[3]
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]], np.float32)
    x = x @ (_YIQ_TO_RGB @ rot @ _RGB_TO_YIQ).T
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _ellipses(shape: tuple[int, int], count: int, centres: np.ndarray, radii: np.ndarray, angles: np.ndarray
              ) -> np.ndarray:
    """Boolean image of filled ellipses (centres (count, 2) as (u, v), radii (count, 2), degrees)."""
    canvas = np.zeros(shape, np.uint8)
    for k in range(count):
        cv2.ellipse(canvas, (int(round(centres[k, 0])), int(round(centres[k, 1]))),
                    (max(1, int(round(radii[k, 0]))), max(1, int(round(radii[k, 1])))),
                    float(angles[k]), 0.0, 360.0, 1, thickness=-1)
    return canvas.astype(bool)


def mask_noise(mask: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Perturb an instance mask the way a segmenter's masks differ from the truth.

    With probability ``cfg.mask_noise``: erode or dilate (or neither) by up to
    ``mask_erode_px`` / ``mask_dilate_px`` pixels, then punch up to ``mask_holes`` elliptic
    holes centred on mask pixels. A result without any pixel falls back to the input mask (a
    segmenter that loses an object gives no instance at all, which is not what is trained).

    Parameters
    ----------
    mask : (H, W) bool
        Non-empty true mask.
    cfg : AugmentConfig
    rng : numpy.random.Generator
        Draws a fixed number of values (plus the hole parameters), in a fixed order.

    Returns
    -------
    (H, W) bool
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2 or not mask.any():
        raise InputError("mask", f"must be a non-empty (H, W) mask, got shape {mask.shape}")
    apply, which, radius_u = rng.uniform(size=3)
    n_holes = int(rng.integers(0, cfg.mask_holes + 1))
    if apply >= cfg.mask_noise:
        return mask.copy()
    out = mask.astype(np.uint8)
    if which < 1 / 3 and cfg.mask_erode_px >= 1:
        out = cv2.erode(out, _disc(1 + int(radius_u * cfg.mask_erode_px)))
    elif which > 2 / 3 and cfg.mask_dilate_px >= 1:
        out = cv2.dilate(out, _disc(1 + int(radius_u * cfg.mask_dilate_px)))
    out = out.astype(bool)
    if n_holes and out.any():
        vs, us = np.nonzero(mask)
        extent = max(us.max() - us.min() + 1, vs.max() - vs.min() + 1)
        pick = rng.integers(0, us.size, size=n_holes)
        radii = rng.uniform(0.3, 1.0, size=(n_holes, 2)) * cfg.hole_radius * extent
        angles = rng.uniform(0.0, 180.0, size=n_holes)
        out &= ~_ellipses(mask.shape, n_holes, np.stack([us[pick], vs[pick]], axis=1), radii, angles)
    return out if out.any() else mask.copy()


def crop_jitter(cfg: AugmentConfig, rng: np.random.Generator) -> tuple[float, float, float] | None:
    """``(dx, dy, scale)`` for ``box_from_mask(..., jitter=...)``, or None when both are off."""
    u = rng.uniform(-1.0, 1.0, size=3)
    if cfg.crop_shift == 0 and cfg.crop_scale == 0:
        return None
    return float(cfg.crop_shift * u[0]), float(cfg.crop_shift * u[1]), float(1 + cfg.crop_scale * u[2])


def depth_dropout(depth: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Zero up to ``depth_holes`` random ellipses of a raw depth map, with probability
    ``cfg.depth_dropout`` (extra sensor holes: hole filling is what the depth net learns).

    Parameters
    ----------
    depth : (H, W) float
        Raw depth, metres, 0 = invalid.

    Returns
    -------
    (H, W) same dtype
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError("depth", f"must be (H, W), got shape {depth.shape}")
    apply = rng.uniform()
    n = int(rng.integers(1, cfg.depth_holes + 1)) if cfg.depth_holes >= 1 else 0
    centres = rng.uniform(0.0, 1.0, size=(n, 2)) * [depth.shape[1], depth.shape[0]]
    radii = rng.uniform(0.03, 0.15, size=(n, 2)) * max(depth.shape)
    angles = rng.uniform(0.0, 180.0, size=n)
    if apply >= cfg.depth_dropout or n == 0:
        return depth.copy()
    out = depth.copy()
    out[_ellipses(depth.shape, n, centres, radii, angles)] = 0
    return out


def degrade(rgb: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Blur (with probability ``cfg.blur``) and add Gaussian pixel noise to a uint8 RGB patch.

    Parameters
    ----------
    rgb : (H, W, 3) uint8

    Returns
    -------
    (H, W, 3) uint8
        Same shape; noise of a standard deviation uniform in ``[0, cfg.pixel_noise]`` / 255.
    """
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError("rgb", f"must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    apply, sigma, std = rng.uniform(size=3)
    noise = rng.standard_normal(rgb.shape, dtype=np.float32)
    x = rgb.astype(np.float32)
    if apply < cfg.blur and cfg.blur_sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=max(0.3, float(sigma) * cfg.blur_sigma))
    x = x + noise * np.float32(std * cfg.pixel_noise)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)
