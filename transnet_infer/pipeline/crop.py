"""Square instance patches and their affine map to the image (docs/ARCHITECTURE.md, "Crop").

A box is a square of the image in continuous pixel coordinates (integer = pixel centre, pixel k
covers [k - 0.5, k + 0.5]). Its P x P patch samples the square at the patch pixel centres

    u = cx - side / 2 + (j + 0.5) * side / P,    v = cy - side / 2 + (i + 0.5) * side / P

for patch row i and column j. Affine maps act on (x, y) = (column, row) like OpenCV's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..inputs import check_int

# The dtypes OpenCV resamples with every interpolation (bool travels as uint8).
_DTYPES = (np.bool_, np.uint8, np.uint16, np.int16, np.float32, np.float64)
_INTERPOLATIONS = {getattr(cv2, n): n for n in ("INTER_NEAREST", "INTER_LINEAR", "INTER_CUBIC")}


@dataclass(frozen=True)
class CropBox:
    """A square image region and the size of the patch that samples it.

    Attributes
    ----------
    cx, cy : float
        Centre of the square, image pixel coordinates.
    side : float
        Side of the square in image pixels (> 0).
    patch_size : int
        P, the patch is P x P pixels.
    """

    cx: float
    cy: float
    side: float
    patch_size: int

    def __post_init__(self):
        if not (np.isfinite(self.cx) and np.isfinite(self.cy)):
            raise InputError("box", f"centre must be finite, got ({self.cx}, {self.cy})")
        if not (np.isfinite(self.side) and self.side > 0):
            raise InputError("box", f"side must be finite and > 0, got {self.side}")
        # Store a plain int: a numpy integer would not serialise to JSON like the manifest's value.
        object.__setattr__(self, "patch_size", check_int(self.patch_size, "box.patch_size"))

    @property
    def scale(self) -> float:
        """Image pixels per patch pixel."""
        return self.side / self.patch_size

    def _origin(self) -> tuple[float, float]:
        """Image coordinates of the centre of patch pixel (0, 0)."""
        half = self.side / 2 - self.scale / 2
        return self.cx - half, self.cy - half

    def patch_to_image(self) -> np.ndarray:
        """Affine map (2, 3) taking patch (x=j, y=i) to image (u, v)."""
        s = self.scale
        u0, v0 = self._origin()
        return np.array([[s, 0.0, u0], [0.0, s, v0]])

    def image_to_patch(self) -> np.ndarray:
        """Affine map (2, 3) taking image (u, v) to patch (x=j, y=i); inverse of patch_to_image."""
        s = self.scale
        u0, v0 = self._origin()
        return np.array([[1.0 / s, 0.0, -u0 / s], [0.0, 1.0 / s, -v0 / s]])

    def to_image(self, i, j) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates (u, v) of patch points (row i, column j), any equal shapes."""
        u0, v0 = self._origin()
        s = self.scale
        return u0 + np.asarray(j, dtype=np.float64) * s, v0 + np.asarray(i, dtype=np.float64) * s

    def to_patch(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Patch coordinates (row i, column j) of image points (u, v); inverse of :meth:`to_image`."""
        u0, v0 = self._origin()
        s = self.scale
        return (np.asarray(v, dtype=np.float64) - v0) / s, (np.asarray(u, dtype=np.float64) - u0) / s

    def patch_pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates (u, v) of every patch pixel centre, each (P, P) float64 [row, col]."""
        i, j = np.indices((self.patch_size, self.patch_size), dtype=np.float64)
        return self.to_image(i, j)


def mask_bounds(mask) -> tuple[int, int, int, int]:
    """Inclusive pixel bounding box ``(v0, v1, u0, u1)`` (rows, then columns) of a mask.

    Parameters
    ----------
    mask : array_like, shape (H, W)
        Boolean, or numeric where non-zero is inside.

    Raises
    ------
    InputError
        For an empty mask.
    """
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        m = m != 0
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        raise InputError("mask", "is empty (no pixel inside)")
    v0, v1 = int(rows[0]), int(rows[-1])
    # The columns from the mask's rows only: a second pass over a band, not over the image.
    cols = np.flatnonzero(m[v0 : v1 + 1].any(axis=0))
    return v0, v1, int(cols[0]), int(cols[-1])


def box_from_mask(mask, crop_scale: float, min_crop_px: float, patch_size: int, jitter=None) -> CropBox:
    """Square crop box of an instance mask.

    The centre is the centre of the mask's inclusive pixel bounding box; the side is its larger
    extent (in pixels, u1 - u0 + 1) times ``crop_scale``, at least ``min_crop_px``.

    Parameters
    ----------
    mask : array_like, shape (H, W)
        Instance mask (boolean, or numeric where non-zero is inside).
    crop_scale : float
        Side over the mask's larger extent (> 0; the manifest's, checked when it is loaded).
    min_crop_px : float
        Smallest side in image pixels (>= 0).
    patch_size : int
        P of the resulting box.
    jitter : tuple of 3 floats, optional
        Training augmentation ``(dx, dy, scale)``: the centre moves by ``(dx, dy) * side`` and the
        side is multiplied by ``scale`` (> 0), both relative to the un-jittered side; the result is
        still at least ``min_crop_px``. None (inference) means no jitter.

    Returns
    -------
    CropBox

    Raises
    ------
    InputError
        For an empty mask or a malformed jitter (training's own argument).
    """
    v0, v1, u0, u1 = mask_bounds(mask)
    cx, cy = (u0 + u1) / 2, (v0 + v1) / 2
    side = max(max(u1 - u0 + 1, v1 - v0 + 1) * float(crop_scale), float(min_crop_px))
    if jitter is not None:
        try:
            dx, dy, scale = (float(x) for x in jitter)
        except (TypeError, ValueError):
            raise InputError("jitter", f"must be a (dx, dy, scale) triple, got {jitter!r}") from None
        if not (np.isfinite(dx) and np.isfinite(dy) and np.isfinite(scale) and scale > 0):
            raise InputError("jitter", f"needs finite dx, dy and scale > 0, got {jitter!r}")
        cx, cy = cx + dx * side, cy + dy * side
        side = max(side * scale, float(min_crop_px))
    return CropBox(cx=float(cx), cy=float(cy), side=float(side), patch_size=patch_size)


def crop_patch(image, box: CropBox, interpolation: int) -> np.ndarray:
    """Resample the box's square of an image into a P x P patch.

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, C)
        uint8, uint16, int16, float32 or float64 image, or a boolean mask.
    box : CropBox
        The square and P.
    interpolation : int
        ``cv2.INTER_NEAREST``, ``cv2.INTER_LINEAR`` or ``cv2.INTER_CUBIC``.

    Returns
    -------
    numpy.ndarray, shape (P, P) or (P, P, C), the image's dtype
        Samples at the patch pixel centres; 0 (False) where they fall outside the image.
    """
    if interpolation not in _INTERPOLATIONS:
        names = ", ".join(f"cv2.{n}" for n in _INTERPOLATIONS.values())
        raise InputError("interpolation", f"must be one of {names}, got {interpolation!r}")
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] == 0 or img.shape[1] == 0:
        raise InputError("image", f"must be a non-empty (H, W) or (H, W, C) array, got shape {img.shape}")
    if img.dtype.type not in _DTYPES:
        names = ", ".join(np.dtype(t).name for t in _DTYPES)
        raise InputError("image", f"dtype {img.dtype} cannot be resampled; use one of {names}")
    is_bool = img.dtype == np.bool_
    src = np.ascontiguousarray(img.view(np.uint8) if is_bool else img)
    p = box.patch_size
    # WARP_INVERSE_MAP: the matrix given is the destination -> source map, i.e. patch -> image,
    # so patch pixel (j, i) reads the image at exactly the point ARCHITECTURE.md prescribes.
    try:
        out = cv2.warpAffine(
            src,
            box.patch_to_image(),
            (p, p),
            flags=interpolation | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    except cv2.error as exc:
        raise InputError("image", f"cannot be resampled ({img.dtype}, {img.shape}): {exc}") from None
    # OpenCV drops a trailing channel axis of length 1.
    out = out.reshape((p, p) + img.shape[2:])
    return out.view(np.bool_) if is_bool else out


def crop_instance(rgb, depth, mask, box: CropBox) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop one instance's RGB, raw depth and mask patches.

    RGB is resampled bilinearly, depth and mask by nearest neighbour (bilinear depth across an
    edge invents depths on neither surface). Outside the image: RGB 0, depth 0, mask False.

    The images are used as given, as ``transnet_infer.inputs`` leaves them for the Estimator
    (the dataset readers give training the same): they are not re-checked here.

    Parameters
    ----------
    rgb : numpy.ndarray, shape (H, W, 3), uint8
        Colour image, channel order R, G, B.
    depth : numpy.ndarray, shape (H, W), floating point
        Raw depth in metres; 0, NaN, inf and negative values are invalid.
    mask : numpy.ndarray, shape (H, W), bool
        Instance mask.
    box : CropBox
        The square to crop.

    Returns
    -------
    rgb_patch : numpy.ndarray, (P, P, 3) uint8
    depth_patch : numpy.ndarray, (P, P) float32
        Metres; every invalid value (also NaN, inf, negative) is 0.
    mask_patch : numpy.ndarray, (P, P) bool
    """
    # Nearest resampling copies values unchanged, so invalid values are cleaned on the small patch.
    d = crop_patch(depth.astype(np.float32, copy=False), box, cv2.INTER_NEAREST)
    d[~(np.isfinite(d) & (d > 0))] = 0
    return crop_patch(rgb, box, cv2.INTER_LINEAR), d, crop_patch(mask, box, cv2.INTER_NEAREST)
