"""Contact sheet of generated frames: colour, raw depth, true depth, normals, labels per row.

``python -m export.synth.contact_sheet ROOT --out sheet.png [--frames 4]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from export.synth.writer import FACTOR_DEPTH
from transnet_infer.errors import DatasetError


def colour_depth(depth_m: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Turbo colour map of depth in [lo, hi] (BGR), black where invalid."""
    t = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0, 1)
    out = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[depth_m <= 0] = 0
    return out


def colour_labels(label: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random colour per label value (BGR), black background."""
    rng = np.random.default_rng(0)
    lut = rng.integers(60, 256, (65536, 3), dtype=np.uint8)
    lut[0] = 0
    return lut[label.astype(np.int64)]


def frame_row(scene: Path, frame: str) -> np.ndarray:
    """One row of tiles for frame id ``frame`` (e.g. "000000") of a scene folder."""
    def read(suffix: str, flags: int) -> np.ndarray:
        path = scene / f"{frame}-{suffix}.png"
        img = cv2.imread(str(path), flags)
        if img is None:
            raise DatasetError(path, "missing or unreadable")
        return img

    colour = read("color", cv2.IMREAD_COLOR)
    raw = read("depth", cv2.IMREAD_UNCHANGED) / FACTOR_DEPTH
    true = read("depth_true", cv2.IMREAD_UNCHANGED) / FACTOR_DEPTH
    valid = true[true > 0]
    lo, hi = (np.percentile(valid, 1), np.percentile(valid, 99)) if valid.size else (0.0, 1.0)
    normals = read("normal_true", cv2.IMREAD_COLOR)
    label = read("label", cv2.IMREAD_UNCHANGED)
    return np.hstack([colour, colour_depth(raw, lo, hi), colour_depth(true, lo, hi), normals,
                      colour_labels(label)])


def contact_sheet(root: Path, n_frames: int = 4) -> np.ndarray:
    """Rows for the first frame of the first ``n_frames`` scenes found under root (BGR)."""
    scenes = sorted(p.parent for p in Path(root).glob("*/*/000000-color.png"))
    if not scenes:
        raise DatasetError(root, "no frames found (expected <root>/<set>/<scene>/000000-color.png)")
    rows = [frame_row(s, "000000") for s in scenes[:n_frames]]
    header = np.zeros((22, rows[0].shape[1], 3), np.uint8)
    w = rows[0].shape[1] // 5
    for k, name in enumerate(("colour", "raw depth", "true depth", "normals", "labels")):
        cv2.putText(header, name, (k * w + 6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([header, *rows])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.synth.contact_sheet")
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--frames", type=int, default=4)
    a = p.parse_args(argv)
    cv2.imwrite(str(a.out), contact_sheet(a.root, a.frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
