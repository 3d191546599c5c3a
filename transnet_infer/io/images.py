"""Image files of docs/SPEC.md §1.1, §1.3, §1.6: colour, uint16 depth, labels and encoded normals.

Readers return arrays in the in-memory conventions of docs/SPEC.md §1 (RGB channel order, float32
metres with 0 = invalid, unit normals with 0 = none) and raise :class:`DatasetError` naming the
file when it is missing, unreadable, truncated, or of the wrong bit depth or channel count.
Writers take the in-memory form and raise :class:`InputError` for unusable arrays.

Files are read as bytes and decoded with ``cv2.imdecode`` (``cv2.imread`` fails silently on
non-ASCII paths on some platforms). PNG files are checked chunk by chunk before decoding, so a
truncated file is reported as such instead of as an opaque decoder failure.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError, InputError
from .walk import file_problem

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# A unit normal quantised to uint8 per channel has a decoded length within sqrt(3)/255 of 1; a
# pixel much further off is not the docs/SPEC.md §1.6 encoding (or not a normal map at all).
_NORMAL_LENGTH_TOLERANCE = 0.25


def _png_structure_problem(data: bytes) -> str | None:
    """What is wrong with the chunk structure of PNG bytes, or None when it is complete.

    Walks the chunks (4-byte length, 4-byte type, data, 4-byte CRC) up to ``IEND``.
    """
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        chunk_type = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > len(data):
            return (
                f"truncated PNG: chunk {chunk_type!r} at byte {pos} needs {end} bytes, "
                f"the file has {len(data)}"
            )
        if chunk_type == b"IEND":
            return None
        pos = end
    return f"truncated PNG: no IEND chunk in {len(data)} bytes"


def _read_image(path: str | Path) -> np.ndarray:
    """Decode an image file unchanged (bit depth and channels as stored; colour as BGR)."""
    path = Path(path)
    problem = file_problem(path)
    if problem:
        raise DatasetError(path, problem)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc}") from exc
    if not data:
        raise DatasetError(path, "empty file (0 bytes)")
    if data.startswith(_PNG_SIGNATURE):
        problem = _png_structure_problem(data)
        if problem:
            raise DatasetError(path, problem)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # OpenCV asserts on some malformed inputs instead of returning None
        raise DatasetError(path, f"not a decodable image ({len(data)} bytes): {exc.err}") from None
    if image is None:
        raise DatasetError(path, f"not a decodable image ({len(data)} bytes)")
    return image


def _describe(image: np.ndarray) -> str:
    channels = 1 if image.ndim == 2 else image.shape[2]
    return f"{image.dtype.itemsize * 8}-bit, {channels} channel(s), shape {image.shape}"


def _check_unit(unit: float) -> float:
    """The depth unit as a float; InputError unless it is finite and positive."""
    try:
        value = float(unit)
    except (TypeError, ValueError) as exc:
        raise InputError("unit", f"must be a number (metres per raw unit), got {unit!r}") from exc
    if not math.isfinite(value) or value <= 0:
        raise InputError("unit", f"must be finite and > 0 (metres per raw unit), got {unit!r}")
    return value


def _write_png(path: str | Path, image: np.ndarray) -> None:
    path = Path(path)
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise DatasetError(path, f"PNG encoding failed for an array of {_describe(image)}")
    try:
        path.write_bytes(buffer.tobytes())
    except OSError as exc:
        raise DatasetError(path, f"cannot write: {exc}") from exc


# ---------------------------------------------------------------- colour


def read_color(path: str | Path) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 in RGB order (an alpha channel is dropped).

    Raises
    ------
    DatasetError
        Missing, unreadable or truncated file; not 8-bit; not 3 or 4 channels.
    """
    image = _read_image(path)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise DatasetError(path, f"expected an 8-bit RGB (or RGBA) image, got {_describe(image)}")
    return np.ascontiguousarray(image[:, :, 2::-1])


def write_color(path: str | Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB array as an 8-bit PNG."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError("rgb", f"expected (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    _write_png(path, np.ascontiguousarray(rgb[:, :, ::-1]))


# ---------------------------------------------------------------- depth


def depth_to_metres(raw: np.ndarray, unit: float) -> np.ndarray:
    """Convert raw uint16 depth to float32 metres.

    Parameters
    ----------
    raw : (H, W) uint16
        Raw values; 0 is invalid and stays 0.
    unit : float
        Metres per raw unit (ClearPose: ``1 / factor_depth``). Never guessed.

    Returns
    -------
    (H, W) float32
        ``raw * unit``, computed in float64 and rounded once to float32.
    """
    unit = _check_unit(unit)
    raw = np.asarray(raw)
    if raw.dtype != np.uint16:
        raise InputError("raw", f"expected uint16 raw depth, got {raw.dtype}")
    return (raw.astype(np.float64) * unit).astype(np.float32)


def metres_to_raw(depth: np.ndarray, unit: float) -> np.ndarray:
    """Convert depth in metres to raw uint16 units, rounding to the nearest unit.

    Invalid depths (0, negative, NaN, inf; docs/SPEC.md §1.3) become 0. Depths below half a unit round to
    0 and so become invalid too.

    Raises
    ------
    InputError
        A valid depth does not fit in uint16 at this unit.
    """
    unit = _check_unit(unit)
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    raw = np.zeros(depth.shape, dtype=np.float64)
    raw[valid] = np.rint(depth[valid] / unit)
    if raw.size and raw.max() > np.iinfo(np.uint16).max:
        raise InputError(
            "depth",
            f"max depth {depth[valid].max():.4g} m is {raw.max():.0f} units of {unit:g} m, "
            "beyond uint16 (65535)",
        )
    return raw.astype(np.uint16)


def read_depth_raw(path: str | Path) -> np.ndarray:
    """Read a single-channel 16-bit depth image as (H, W) uint16 raw values."""
    image = _read_image(path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise DatasetError(path, f"expected a 16-bit single-channel depth image, got {_describe(image)}")
    return image


def read_depth(path: str | Path, unit: float) -> np.ndarray:
    """Read a uint16 depth PNG as (H, W) float32 metres (0 = invalid), ``unit`` metres per raw unit."""
    return depth_to_metres(read_depth_raw(path), unit)


def write_depth(path: str | Path, depth: np.ndarray, unit: float) -> None:
    """Write (H, W) depth in metres as a uint16 PNG of ``unit`` metres per raw unit."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError("depth", f"expected (H, W), got shape {depth.shape}")
    _write_png(path, metres_to_raw(depth, unit))


# ---------------------------------------------------------------- labels


def read_label(path: str | Path) -> np.ndarray:
    """Read an 8- or 16-bit label image (object id per pixel, 0 = background) as (H, W) int32.

    A grey label stored as 3 equal colour channels is accepted; anything else with several
    channels (a palette image expanded to colour, for instance) is an error, because its
    values are not the ids.
    """
    image = _read_image(path)
    if image.dtype not in (np.uint8, np.uint16):
        raise DatasetError(path, f"expected an 8- or 16-bit label image, got {_describe(image)}")
    if image.ndim == 3:
        if image.shape[2] != 3 or not (
            np.array_equal(image[:, :, 0], image[:, :, 1]) and np.array_equal(image[:, :, 0], image[:, :, 2])
        ):
            raise DatasetError(
                path, f"expected a single-channel label image (or 3 equal channels), got {_describe(image)}"
            )
        image = image[:, :, 0]
    return image.astype(np.int32)


def write_label(path: str | Path, label: np.ndarray) -> None:
    """Write (H, W) integer ids as a PNG: 8-bit when every id is below 256, else 16-bit."""
    label = np.asarray(label)
    if label.ndim != 2 or not np.issubdtype(label.dtype, np.integer):
        raise InputError("label", f"expected (H, W) integers, got {label.dtype} {label.shape}")
    if label.size and (label.min() < 0 or label.max() > np.iinfo(np.uint16).max):
        raise InputError("label", f"ids must lie in [0, 65535], got [{label.min()}, {label.max()}]")
    dtype = np.uint8 if not label.size or label.max() < 256 else np.uint16
    _write_png(path, label.astype(dtype))


# ---------------------------------------------------------------- normals


def encode_normals(normals: np.ndarray) -> np.ndarray:
    """Encode unit normals as uint8 RGB per docs/SPEC.md §1.6: ``round((n + 1) / 2 * 255)``.

    Parameters
    ----------
    normals : (H, W, 3) float
        Camera-frame normals, channels x, y, z; normalised to unit length before encoding.
        Pixels that are all zero or not finite have no normal and encode as (0, 0, 0).

    Returns
    -------
    (H, W, 3) uint8
        Channels in x, y, z (= R, G, B) order.
    """
    normals = np.asarray(normals, dtype=np.float64)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise InputError("normals", f"expected (H, W, 3), got shape {normals.shape}")
    none = ~np.isfinite(normals).all(axis=2) | ~normals.any(axis=2)
    vectors = np.where(none[:, :, None], 0.0, normals)
    length = np.linalg.norm(vectors, axis=2, keepdims=True)
    unit = vectors / np.where(length > 0, length, 1.0)
    encoded = np.rint((unit + 1.0) / 2.0 * 255.0).astype(np.uint8)
    encoded[none] = 0
    return encoded


def _decode_normals_with_length(encoded: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decoded unit normals, the decoded length of each pixel, and the no-normal mask."""
    encoded = np.asarray(encoded)
    if encoded.dtype != np.uint8 or encoded.ndim != 3 or encoded.shape[2] != 3:
        raise InputError("encoded", f"expected (H, W, 3) uint8, got {encoded.dtype} {encoded.shape}")
    vectors = encoded.astype(np.float64) / 255.0 * 2.0 - 1.0
    length = np.linalg.norm(vectors, axis=2)
    none = ~encoded.any(axis=2)
    safe = np.where(none | (length == 0), 1.0, length)
    normals = vectors / safe[:, :, None]
    normals[none] = 0.0
    return normals.astype(np.float32), length, none


def decode_normals(encoded: np.ndarray) -> np.ndarray:
    """Decode docs/SPEC.md §1.6 uint8 RGB normals to (H, W, 3) float32 unit vectors; (0, 0, 0) decodes to 0.

    Decoded vectors are re-normalised, which removes most of the quantisation error in length.
    """
    return _decode_normals_with_length(encoded)[0]


def read_normals(path: str | Path) -> np.ndarray:
    """Read an encoded normal PNG (docs/SPEC.md §1.6) as (H, W, 3) float32 unit normals, 0 = none.

    Raises
    ------
    DatasetError
        Not an 8-bit 3-channel image, or a pixel that is neither (0, 0, 0) nor the encoding
        of a unit vector.
    """
    image = _read_image(path)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise DatasetError(path, f"expected an 8-bit 3-channel normal image, got {_describe(image)}")
    normals, length, none = _decode_normals_with_length(np.ascontiguousarray(image[:, :, ::-1]))
    bad = ~none & (np.abs(length - 1.0) > _NORMAL_LENGTH_TOLERANCE)
    if bad.any():
        v, u = np.argwhere(bad)[0]
        raise DatasetError(
            path,
            f"{int(bad.sum())} pixel(s) encode no unit vector (first at u={u}, v={v}: decoded length "
            f"{length[v, u]:.3f}); expected (n + 1) / 2 * 255 with (0, 0, 0) for none",
        )
    return normals


def write_normals(path: str | Path, normals: np.ndarray) -> None:
    """Write (H, W, 3) camera-frame normals as a docs/SPEC.md §1.6 encoded PNG."""
    _write_png(path, np.ascontiguousarray(encode_normals(normals)[:, :, ::-1]))
