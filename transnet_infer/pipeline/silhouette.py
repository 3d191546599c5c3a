"""The instance's silhouette as an upright view of it, and the azimuth read from it (docs/ARCHITECTURE.md,
"x from the silhouette").

Stage 1's depth loses a handle along the view (docs/RESULTS.md, "The tableware's handle from
geometry"); the mask keeps its outline. The mask is seen again from a virtual camera at the same
centre that looks at the instance's estimated centre with no roll about its estimated z: a
rotation about the camera centre, so the mask maps exactly by a homography. In that view the
object stands upright in the middle, and an azimuth about z is measured from the horizontal
direction away from the camera (``forward``) toward the view's right (``side``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Below this |sin| between the view ray and z the camera looks (nearly) along z, and the view has
# no up direction to align to.
MIN_TILT = 0.05
_TINY = 1e-12
# The symmetries of x a reading serves, and the period of the azimuth read for each (read_azimuth).
PERIODS = {"none": 1, "two_fold": 2}


@dataclass(frozen=True)
class ViewFrame:
    """The upright virtual camera of one instance, in the camera frame (float64).

    ``rotation``'s columns are the virtual camera's axes: x (right; horizontal, i.e. perpendicular
    to z), y (down in the view: z points up in it) and its optical axis (toward the centre).
    ``forward`` is the horizontal direction away from the camera, and ``elevation`` (radians) how
    far the view looks down on the object (negative from below).
    """

    rotation: np.ndarray
    forward: np.ndarray
    elevation: float

    @property
    def side(self) -> np.ndarray:
        """The view's right: horizontal, a quarter turn about z from ``forward``."""
        return self.rotation[:, 0]


def view_frame(t, z) -> ViewFrame | None:
    """The upright view of an object centred at ``t`` with up axis ``z``.

    Parameters
    ----------
    t : array_like, (3,)
        The object's centre, camera frame (any length > 0; only its direction is used).
    z : array_like, (3,)
        The object's z axis (any length > 0).

    Returns
    -------
    ViewFrame or None
        None when the ray to ``t`` is within ``asin(MIN_TILT)`` of z (a view along the axis).
    """
    c = np.asarray(t, dtype=np.float64)
    zh = np.asarray(z, dtype=np.float64)
    c = c / np.linalg.norm(c)
    zh = zh / np.linalg.norm(zh)
    up = zh - (zh @ c) * c
    tilt = np.linalg.norm(up)
    if not tilt >= MIN_TILT:
        return None
    up /= tilt
    side = np.cross(-up, c)
    forward = c - (c @ zh) * zh
    forward /= np.linalg.norm(forward)
    return ViewFrame(np.stack([side, -up, c], axis=1), forward, float(np.arcsin(np.clip(-(c @ zh), -1, 1))))


def azimuth(x, frame: ViewFrame) -> float:
    """The azimuth (radians, in (-pi, pi]) of a horizontal direction ``x``: 0 along ``frame.forward``,
    pi / 2 along ``frame.side``."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.arctan2(x @ frame.side, x @ frame.forward))


def axis_at(phi: float, frame: ViewFrame) -> np.ndarray:
    """The unit horizontal direction at azimuth ``phi`` (radians) of ``frame``; inverse of ``azimuth``."""
    return np.cos(phi) * frame.forward + np.sin(phi) * frame.side


def upright_view(mask, K, origin: tuple[int, int], frame: ViewFrame, size: int, fill: float,
                 supersample: int) -> tuple[np.ndarray, float] | None:
    """The mask as the upright virtual camera sees it, scaled so that it fills ``fill`` of a square.

    Parameters
    ----------
    mask : numpy.ndarray, (h, w), bool
        The instance's mask, or a window of it whose pixel (0, 0) is the frame's pixel ``origin``.
    K : numpy.ndarray, (3, 3)
        The frame's intrinsics.
    origin : (int, int)
        (u0, v0): the frame pixel of the window's first column and row.
    frame : ViewFrame
    size : int
        Side of the square view, pixels.
    fill : float
        The fraction of the side that the mask's larger extent in the view takes, in (0, 1].
    supersample : int
        The view is warped at ``supersample`` times ``size`` and averaged down, so that its pixels
        hold the mask's coverage rather than a point sample.

    Returns
    -------
    (numpy.ndarray, float) or None
        The (size, size) float32 coverage in [0, 1], its centre at the centre of the mask's extent
        in the view; and the half-side of the square in the virtual camera's normalised image
        coordinates (the tangent of its half-angle: times the distance, a length). None for an
        empty mask or one with a pixel behind the virtual camera.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    uv = np.concatenate(contours)[:, 0].astype(np.float64) + np.asarray(origin, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    to_view = frame.rotation.T @ np.linalg.inv(K)
    q = np.column_stack([uv, np.ones(len(uv))]) @ to_view.T
    if not (q[:, 2] > _TINY).all():
        return None
    xy = q[:, :2] / q[:, 2:]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre = (lo + hi) / 2
    # Half a source pixel at least, so that a one-pixel mask keeps a finite scale.
    half = max(float((hi - lo).max()) / 2, 0.5 / float(K[0, 0])) / fill
    big = size * supersample
    scale = big / (2 * half)
    Kv = np.array([[scale, 0.0, big / 2 - scale * centre[0]], [0.0, scale, big / 2 - scale * centre[1]], [0, 0, 1]])
    shift = np.array([[1.0, 0.0, origin[0]], [0.0, 1.0, origin[1]], [0.0, 0.0, 1.0]])
    H = Kv @ to_view @ shift
    warped = cv2.warpPerspective(m.astype(np.float32), H, (big, big), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    view = cv2.resize(warped, (size, size), interpolation=cv2.INTER_AREA)
    return np.clip(view, 0.0, 1.0), half


def one_hot_length(categories: int) -> int:
    """Length of the category one-hot that ends the view vector of a graph serving ``categories``
    categories: none for a graph of one."""
    return categories if categories > 1 else 0


def view_numbers(frame: ViewFrame, half: float, t, length_scale: float) -> tuple[float, float]:
    """The view's two numbers: the sine of its elevation, and the half-side of ``upright_view``
    (normalised coordinates) times the distance |t| to the centre, over ``length_scale`` metres."""
    return float(np.sin(frame.elevation)), float(half * np.linalg.norm(np.asarray(t, dtype=np.float64)) / length_scale)


def view_vector(numbers, slots, categories: int) -> np.ndarray:
    """(n, 2 + one_hot_length(categories)) float32: each view's two numbers (``view_numbers``) and
    the one-hot of its category's slot in the graph's categories."""
    numbers = np.asarray(numbers, dtype=np.float32).reshape(-1, 2)
    n = one_hot_length(categories)
    if not n:
        return numbers
    return np.concatenate([numbers, np.eye(n, dtype=np.float32)[np.asarray(slots, dtype=np.int64)]], axis=1)


def bin_centres(bins: int) -> np.ndarray:
    """Azimuths (radians) of ``bins`` equal bins around the circle, the first centred on 0."""
    return 2 * np.pi * np.arange(bins) / bins


def read_azimuth(logits, window: int, period: int = 1) -> tuple[float, float]:
    """The azimuth and its confidence from a row of bin scores.

    Parameters
    ----------
    logits : array_like, (bins,)
        Unnormalised log-probabilities of the bins of ``bin_centres``.
    window : int
        Bins on each side of the most probable one that are averaged with it.
    period : {1, 2}
        2 for an axis known up to its sign: the probability of each bin and of the opposite one
        are added first (``bins`` even), and the azimuth is read on the half circle.

    Returns
    -------
    (float, float)
        The circular mean (radians; in (-pi/2, pi/2] for period 2) of the most probable bin and
        its ``window`` neighbours on each side, weighted by probability; and the probability they
        hold together, in [0, 1].
    """
    z = np.asarray(logits, dtype=np.float64)
    p = np.exp(z - z.max())
    p /= p.sum()
    if period == 2:
        p = p[: len(p) // 2] + p[len(p) // 2:]
    elif period != 1:
        raise ValueError(f"period must be 1 or 2, got {period}")
    bins = len(p)
    k = int(np.argmax(p))
    near = np.arange(k - window, k + window + 1) % bins
    w = p[near]
    # On the half circle the angles are doubled, averaged on the full circle and halved back.
    phi = period * bin_centres(period * bins)[near]
    return float(np.arctan2(w @ np.sin(phi), w @ np.cos(phi))) / period, float(w.sum())
