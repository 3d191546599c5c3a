"""Builders of the test datasets, written once: rotations, meshes, frame images, metadata, layouts.

Files are written with cv2, scipy.io and json directly, never with the package's own writers, so
that the readers are tested against an independent writer. Each test module composes its own
data from these pieces; ``make_clearpose`` and ``make_folder`` are the small two-scene dataset
and capture folder that the command-line and engine tests share.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

# ---------------------------------------------------------------- rotations


def rot_x(angle) -> np.ndarray:
    """Rotation by ``angle`` (radians) about x, (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle) -> np.ndarray:
    """Rotation by ``angle`` (radians) about z, (3, 3); independent of transnet_infer.geometry."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------- files


def box_corners(low, high) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box [low, high]."""
    return np.array([(x, y, z) for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])],
                    dtype=np.float64)


def write_obj(path: Path, vertices, extra_lines: Sequence[str] = ("f 1 2 3",)) -> None:
    """A Wavefront .obj of the given vertices (and a face, which the reader ignores)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    path.write_text("\n".join([*lines, *extra_lines]) + "\n")


def write_objects_csv(root: Path, objects: Mapping[int, str], header: str | None = None) -> None:
    """``objects.csv``: one ``id,name`` row per object, after an optional header row."""
    rows = ([header] if header else []) + [f"{i},{name}" for i, name in objects.items()]
    root.mkdir(parents=True, exist_ok=True)
    (root / "objects.csv").write_text("\n".join(rows) + "\n")


def write_pngs(folder: Path, frame_id: str, images: Mapping[str, np.ndarray]) -> None:
    """``<frame_id>-<suffix>.png`` per image; 3-channel images are given in R, G, B order."""
    folder.mkdir(parents=True, exist_ok=True)
    for suffix, image in images.items():
        data = image[..., ::-1] if image.ndim == 3 else image
        assert cv2.imwrite(str(folder / f"{frame_id}-{suffix}.png"), np.ascontiguousarray(data))


def encode_normals(n: np.ndarray) -> np.ndarray:
    """docs/SPEC.md §1.6: uint8 RGB = round((n + 1) / 2 * 255), computed here independently."""
    return np.rint((np.asarray(n, dtype=np.float64) + 1) / 2 * 255).astype(np.uint8)


def meta_fields(ids: Sequence[int], poses: np.ndarray, K, factor_depth: float = 1000.0,
                k_name: str = "intrinsic_matrix", **extra) -> dict:
    """One frame's metadata struct (docs/SPEC.md §3.4): ``poses`` is (3, 4, n) [R | t]."""
    return {"cls_indexes": np.array(ids, float).reshape(-1, 1), "poses": np.asarray(poses, dtype=np.float64),
            k_name: np.array(K, dtype=np.float64), "factor_depth": np.array([[factor_depth]]), **extra}


def save_mat(path: Path, data: Mapping, compress: bool = False) -> None:
    """Write a .mat file with scipy.io (imported here: the ``data`` extra)."""
    import scipy.io as sio

    path.parent.mkdir(parents=True, exist_ok=True)
    sio.savemat(path, dict(data), do_compression=compress)


def write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


# ---------------------------------------------------------------- the small dataset of the CLI and engine tests

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
FACTOR = 1000.0
OBJECTS = {1: "water_cup_1", 2: "bottle_1", 3: "beaker_1"}
# Mesh boxes [low, high] in model coordinates; not box-centred, as in ClearPose.
MESH_BOXES = {
    "water_cup_1": ([-0.04, -0.04, 0.0], [0.04, 0.04, 0.10]),
    "bottle_1": ([-0.035, -0.035, 0.0], [0.035, 0.035, 0.2]),
    "beaker_1": ([-0.03, -0.03, 0.0], [0.03, 0.03, 0.08]),
}
# Model origin of each object per frame: image centres spread over the frame.
PLACES = {1: (-0.12, 0.0, 0.7), 2: (0.1, -0.05, 0.75), 3: (0.05, 0.12, 0.8)}


def pose(object_id: int, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Upright-ish objects (z toward -y of the camera: up), turned a little per frame."""
    R = rot_x(-np.pi / 2 + 0.2) @ rot_z(0.3 * frame + object_id)
    t = np.array(PLACES[object_id]) + [0.01 * frame, 0.0, 0.0]
    return R, t


def frame_images(frame: int, ids=(1, 2, 3)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB, raw depth (mm) and label: a table at 0.9 m and a disc per object at its depth."""
    rng = np.random.default_rng(frame)
    rgb = rng.integers(40, 200, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 900, np.uint16)
    label = np.zeros((H, W), np.uint8)
    v, u = np.mgrid[:H, :W]
    for object_id in ids:
        R, t = pose(object_id, frame)
        low, high = (np.asarray(b) for b in MESH_BOXES[OBJECTS[object_id]])
        centre = t + R @ ((low + high) / 2)
        uc, vc = (K @ centre)[:2] / centre[2]
        disc = (u - uc) ** 2 + (v - vc) ** 2 < 14**2
        label[disc] = object_id
        depth[disc] = int(round(centre[2] * 1000)) - 30
    return rgb, depth, label


def meta_struct(frame: int, ids=(1, 2, 3)) -> dict:
    poses = np.zeros((3, 4, len(ids)))
    for j, object_id in enumerate(ids):
        R, t = pose(object_id, frame)
        poses[:, :3, j], poses[:, 3, j] = R, t
    return meta_fields(ids, poses, K, FACTOR)


def write_frame(scene: Path, frame: int) -> None:
    rgb, depth, label = frame_images(frame)
    write_pngs(scene, f"{frame:06d}", {"color": rgb, "depth": depth, "label": label})


def make_clearpose(root: Path, frames_scene1=(0, 1, 2), frames_scene2=(3, 4)) -> Path:
    """set1/scene1 (metadata.mat) and set1/scene2 (per-frame -meta.mat)."""
    root.mkdir(parents=True)
    write_objects_csv(root, OBJECTS)
    for name, (low, high) in MESH_BOXES.items():
        write_obj(root / "model" / name / f"{name}.obj", box_corners(low, high))
    scene1 = root / "set1" / "scene1"
    for f in frames_scene1:
        write_frame(scene1, f)
    save_mat(scene1 / "metadata.mat", {f"{f:06d}": meta_struct(f) for f in frames_scene1})
    scene2 = root / "set1" / "scene2"
    for f in frames_scene2:
        write_frame(scene2, f)
        save_mat(scene2 / f"{f:06d}-meta.mat", meta_struct(f))
    return root


def make_folder(root: Path, frames=(0, 1, 2)) -> Path:
    """A generic folder: camera.json for the folder, frame 1 overriding its instances."""
    root.mkdir(parents=True)
    for f in frames:
        rgb, depth, label = frame_images(f)
        write_pngs(root, f"{f:06d}", {"color": rgb, "depth": depth, "label": label})
    write_json(root / "camera.json",
               {"K": K.tolist(), "depth_unit": 0.001, "instances": {"1": "water_cup", "2": "bottle_1", "3": "beaker"}})
    write_json(root / "000001-meta.json", {"instances": {"2": 1}})
    return root
