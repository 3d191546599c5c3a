"""Drawing estimates over an image: each instance's 3D box and axes, category colours, a legend."""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from .categories import CATEGORIES
from .geometry import CORNER_SIGNS, project
from .results import InstanceEstimate

# RGB colours per category id, picked to stay distinct on glass-over-table images.
CATEGORY_COLOURS = {
    1: (230, 25, 75),
    2: (60, 180, 75),
    3: (255, 225, 25),
    4: (0, 130, 200),
    5: (245, 130, 48),
    6: (145, 30, 180),
}
AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x red, y green, z blue (RGB)

# The 12 edges of the box: pairs of corners whose signs differ in exactly one coordinate.
BOX_EDGES = tuple(
    (a, b) for a in range(8) for b in range(a + 1, 8) if np.count_nonzero(CORNER_SIGNS[a] != CORNER_SIGNS[b]) == 1
)


def _line(img: np.ndarray, a: np.ndarray, b: np.ndarray, colour, thickness: int) -> None:
    if np.all(np.isfinite(a)) and np.all(np.isfinite(b)):
        # Subpixel-precise anti-aliased lines: cv2 takes integer points with a shift of fractional bits.
        s = 4
        pa = tuple(int(round(x * (1 << s))) for x in a)
        pb = tuple(int(round(x * (1 << s))) for x in b)
        cv2.line(img, pa, pb, colour, thickness, cv2.LINE_AA, shift=s)


def draw_estimates(
    rgb: np.ndarray, K: np.ndarray, instances: Iterable[InstanceEstimate], legend: bool = True, thickness: int = 2
) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3 uint8, RGB) with each instance's box, axes and a legend drawn.

    Box edges take the category colour; the axes start at the box centre and reach the box
    faces (x red, y green, z blue).
    """
    out = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    ids = {c.name: c.id for c in CATEGORIES}
    seen = []
    for e in instances:
        colour = CATEGORY_COLOURS.get(ids.get(e.category, 0), (255, 255, 255))
        if e.category not in seen:
            seen.append(e.category)
        uv = np.stack(project(K, e.corners), axis=-1)
        for a, b in BOX_EDGES:
            _line(out, uv[a], uv[b], colour, thickness)
        ends = e.t[:, None] + e.R * (e.size / 2)  # column k: the centre moved to face k
        axes_uv = np.stack(project(K, np.vstack([e.t[None], ends.T])), axis=-1)
        for k in range(3):
            _line(out, axes_uv[0], axes_uv[k + 1], AXIS_COLOURS[k], thickness)
    if legend and seen:
        _legend(out, seen, ids)
    return out


def _legend(img: np.ndarray, names: list[str], ids: dict[str, int]) -> None:
    scale = max(0.4, img.shape[0] / 1000)
    pad = max(3, int(round(6 * scale)))
    height = int(round(24 * scale))
    font = cv2.FONT_HERSHEY_SIMPLEX
    width = max(cv2.getTextSize(n, font, scale, 1)[0][0] for n in names) + height + 3 * pad
    # A darkened panel keeps the legend readable over any background.
    panel = img[: pad + len(names) * height + pad, : width]
    panel[:] = (panel.astype(np.float32) * 0.35).astype(np.uint8)
    for i, name in enumerate(names):
        y = pad + i * height
        colour = CATEGORY_COLOURS.get(ids.get(name, 0), (255, 255, 255))
        cv2.rectangle(img, (pad, y + 2), (pad + height - 4, y + height - 2), colour, -1)
        cv2.putText(img, name, (2 * pad + height - 4, y + height - 6), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
