"""Writing the ClearPose layout (docs/SPEC.md §3.2): meshes, objects.csv, per-frame PNGs, metadata.mat.

Every file is written to a temporary name in its folder and renamed into place, so an
interrupted run never leaves a half-written file under a final name (resume relies on this).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from export.synth.shapes import Mesh
from transnet_infer.errors import DatasetError

FRAME_SUFFIXES = ("color", "depth", "depth_true", "label", "normal_true")
FACTOR_DEPTH = 1000.0  # raw units per metre (ClearPose)
_MAT_HEADER = "MATLAB 5.0 MAT-file, written by export.synth (transnet-infer)"


def write_atomic(path: Path, data: bytes, keep_identical: bool = False) -> None:
    """Write bytes to ``path`` through a temporary sibling and an atomic rename.

    With ``keep_identical`` an existing file with exactly these bytes is left untouched (a
    resumed run does not rewrite the root's small files).
    """
    path = Path(path)
    if keep_identical and path.exists() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_png(path: Path, img: np.ndarray) -> None:
    """Atomic PNG write (cv2 channel order: pass BGR for colour images)."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise DatasetError(path, f"cv2 could not encode a {img.dtype} {img.shape} image")
    write_atomic(path, buf.tobytes())


def depth_to_png(depth: np.ndarray, factor: float = FACTOR_DEPTH) -> np.ndarray:
    """Metres -> uint16 raw units (0 stays invalid; values beyond 65535 units become invalid)."""
    raw = np.round(np.nan_to_num(depth, nan=0.0) * factor)
    raw[(raw < 0) | (raw > 65535)] = 0
    return raw.astype(np.uint16)


def encode_normals(normals: np.ndarray) -> np.ndarray:
    """docs/SPEC.md §1.6 encoding: uint8 RGB = (n + 1) / 2 * 255; zero vectors -> (0, 0, 0)."""
    out = np.round((normals + 1.0) / 2.0 * 255.0).clip(0, 255).astype(np.uint8)
    out[np.linalg.norm(normals, axis=-1) < 0.5] = 0
    return out


def frame_paths(scene_dir: Path, frame: int) -> dict[str, Path]:
    """The five image files of a frame, by suffix."""
    return {s: Path(scene_dir) / f"{frame:06d}-{s}.png" for s in FRAME_SUFFIXES}


def frame_done(scene_dir: Path, frame: int) -> bool:
    """A frame is finished when all its image files exist (each was renamed into place whole)."""
    return all(p.exists() for p in frame_paths(scene_dir, frame).values())


def write_frame(scene_dir: Path, frame: int, rgb: np.ndarray, raw_depth: np.ndarray, depth_true: np.ndarray,
                label: np.ndarray, normals: np.ndarray, label_dtype: type = np.uint8) -> None:
    """Write a frame's five PNGs; the colour image last, so a frame with colour is complete."""
    paths = frame_paths(scene_dir, frame)
    write_png(paths["depth"], depth_to_png(raw_depth))
    write_png(paths["depth_true"], depth_to_png(depth_true))
    write_png(paths["label"], label.astype(label_dtype))
    write_png(paths["normal_true"], encode_normals(normals)[..., ::-1])
    write_png(paths["color"], rgb[..., ::-1])


def obj_text(mesh: Mesh) -> str:
    """Wavefront OBJ text: 'v x y z' (micrometre precision) and 1-based 'f a b c' lines."""
    v = "\n".join(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices)
    f = "\n".join(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces)
    return f"{v}\n{f}\n"


def write_obj(path: Path, mesh: Mesh) -> None:
    write_atomic(path, obj_text(mesh).encode())


def write_objects_csv(root: Path, names: Mapping[int, str]) -> None:
    """objects.csv as "id,name" lines (ClearPose data/objects.csv form), by id."""
    write_atomic(Path(root) / "objects.csv", "".join(f"{i},{n}\n" for i, n in sorted(names.items())).encode(),
                 keep_identical=True)


def write_json(path: Path, obj: object) -> None:
    write_atomic(path, (json.dumps(obj, indent=1) + "\n").encode(), keep_identical=True)


def frame_record(K: np.ndarray, ids: np.ndarray, poses: np.ndarray, centers: np.ndarray,
                 bboxes: np.ndarray) -> dict[str, np.ndarray]:
    """The per-frame struct of metadata.mat (docs/SPEC.md §3.4) for n instances.

    Parameters
    ----------
    K : (3, 3) intrinsics.
    ids : (n,) object ids (cls_indexes).
    poses : (n, 3, 4) [R | t] model -> camera, metres, t = box centre.
    centers : (n, 2) projected box centres (u, v).
    bboxes : (n, 4) visible-mask boxes (u_min, v_min, u_max, v_max), inclusive pixel indices.
    """
    return {
        "cls_indexes": np.asarray(ids, np.int32).reshape(-1, 1),
        "poses": np.transpose(np.asarray(poses, np.float64).reshape(-1, 3, 4), (1, 2, 0)),
        "intrinsic_matrix": np.asarray(K, np.float64),
        "factor_depth": np.array([[FACTOR_DEPTH]]),
        "center": np.asarray(centers, np.float64).reshape(-1, 2),
        "bbox": np.asarray(bboxes, np.float64).reshape(-1, 4),
    }


def write_metadata(scene_dir: Path, records: Mapping[int, dict[str, np.ndarray]]) -> None:
    """metadata.mat with one struct per frame key "000000", ... (atomic)."""
    from scipy.io import savemat

    buf = io.BytesIO()
    savemat(buf, {f"{k:06d}": v for k, v in sorted(records.items())}, do_compression=True)
    data = bytearray(buf.getvalue())
    # MAT v5's 116-byte descriptive text carries a timestamp: fixed text keeps runs byte-identical
    data[:116] = _MAT_HEADER.ljust(116).encode()
    write_atomic(Path(scene_dir) / "metadata.mat", bytes(data))
