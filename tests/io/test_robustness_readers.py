"""Readers on damaged files: each damage ends in a DatasetError naming the file (and the field).

Complements tests/test_datasets.py and tests/test_folder_reader.py (one example per damage) with
generated damage: PNGs cut at any byte, bytes flipped anywhere, other bit depths and sizes, and
.mat fields removed or replaced by values of any wrong shape or kind. A load either fails with
DatasetError whose ``path`` is the damaged file, or (a flipped byte that a PNG decoder legitimately
ignores) returns arrays of the documented dtypes and shapes. Files are written with cv2 and
scipy.io directly. ``TRANSNET_ROBUSTNESS_EXAMPLES`` raises the number of examples.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io as sio
from builders import encode_normals, meta_fields, save_mat, write_json, write_obj, write_objects_csv, write_pngs
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from transnet_infer.errors import DatasetError
from transnet_infer.io import ClearPoseDataset, FolderDataset

EXAMPLES = int(os.environ.get("TRANSNET_ROBUSTNESS_EXAMPLES", "25"))
PROPERTY = settings(max_examples=EXAMPLES, suppress_health_check=list(HealthCheck))
H, W = 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
SUFFIXES = ("color", "depth", "label", "depth_true", "normal_true")


def _images(seed: int) -> dict[str, np.ndarray]:
    """The five PNGs of a frame, colour and normals in R, G, B order."""
    rng = np.random.default_rng(seed)
    label = np.zeros((H, W), np.uint8)
    label[4:12, 4:14], label[14:22, 16:30] = 1, 2
    n = rng.normal(size=(H, W, 3))
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    return {
        "color": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "depth": rng.integers(500, 1500, (H, W)).astype(np.uint16),
        "label": label,
        "depth_true": rng.integers(500, 1500, (H, W)).astype(np.uint16),
        "normal_true": encode_normals(n),
    }


def _meta() -> dict:
    poses = np.zeros((3, 4, 2))
    poses[:, :3, 0], poses[:, :3, 1] = np.eye(3), np.diag([1.0, -1.0, -1.0])
    poses[:, 3, 0], poses[:, 3, 1] = (0.0, 0.0, 0.8), (0.1, 0.0, 0.9)
    return meta_fields((1, 2), poses, K, 1000.0, center=np.full((2, 2), 8.0), bbox=np.full((2, 4), 3.0))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A ClearPose-layout root with one scene of one frame (metadata.mat) and its meshes."""
    root = tmp_path_factory.mktemp("pristine") / "ds"
    scene = root / "set1" / "scene1"
    write_objects_csv(root, {1: "bottle_1", 2: "bowl_1"})
    for name in ("bottle_1", "bowl_1"):
        write_obj(root / "model" / name / f"{name}.obj", [[-0.03, -0.03, 0.0], [0.03, 0.03, 0.2]], ())
    write_pngs(scene, "000000", _images(0))
    save_mat(scene / "metadata.mat", {"000000": _meta()})
    return root


def _copy(pristine: Path, tmp_path: Path) -> tuple[Path, Path]:
    root = tmp_path / "ds"
    if root.exists():  # hypothesis reuses tmp_path across examples
        shutil.rmtree(root)
    shutil.copytree(pristine, root)
    return root, (root / "set1" / "scene1").resolve()


def _load(root: Path):
    ds = ClearPoseDataset(root)
    return ds.load(ds.refs()[0])


@st.composite
def png_damage(draw):
    """(name, function(bytes, path) -> None) that damages a PNG file in place."""
    kind = draw(st.sampled_from(["cut", "flip", "garbage", "empty", "bits", "size", "channels", "folder"]))
    offset = draw(st.floats(0.0, 1.0))
    value = draw(st.integers(1, 255))

    def damage(path: Path) -> None:
        data = path.read_bytes()
        at = min(int(offset * len(data)), len(data) - 1)
        if kind == "cut":
            path.write_bytes(data[:at])
        elif kind == "flip":
            path.write_bytes(data[:at] + bytes([data[at] ^ value]) + data[at + 1 :])
        elif kind == "garbage":
            path.write_bytes(np.random.default_rng(value).integers(0, 256, 200, dtype=np.uint8).tobytes())
        elif kind == "empty":
            path.write_bytes(b"")
        elif kind == "bits":
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            other = np.uint8 if image.dtype == np.uint16 else np.uint16
            assert cv2.imwrite(str(path), image.astype(other))
        elif kind == "size":
            assert cv2.imwrite(str(path), np.zeros((H + 1, W - 1) + (3,) * (value % 2), np.uint8))
        elif kind == "channels":
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            assert cv2.imwrite(str(path), image[..., 0] if image.ndim == 3 else np.dstack([image] * 3))
        else:
            path.unlink()
            path.mkdir()

    return kind, damage


def harmless(kind: str, suffix: str) -> bool:
    """Damage a reader may accept: a flipped byte the decoder ignores (an ancillary chunk), a grey
    label or depth stored as 3 equal channels (labels only: accepted), a 16-bit label (valid)."""
    return kind == "flip" or (kind in ("channels", "bits") and suffix == "label")


@PROPERTY
@given(suffix=st.sampled_from(SUFFIXES), damage=png_damage())
def test_damaged_png_is_named_or_harmless(pristine, tmp_path, suffix, damage):
    kind, apply = damage
    root, scene = _copy(pristine, tmp_path)
    path = scene / f"000000-{suffix}.png"
    apply(path)
    try:
        frame = _load(root)
    except DatasetError as exc:
        event(f"{kind}: DatasetError")
        # Images of different sizes: the one checked against the colour image is named, with both files.
        assert exc.path == str(path) or (kind == "size" and path.name in str(exc)), str(exc)
        return
    # Only a change the decoder legitimately ignores may pass, and then the frame is well formed.
    event(f"{kind}: loaded")
    assert harmless(kind, suffix), f"{kind} damage of {path.name} was not detected"
    assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.float32 and np.isfinite(frame.depth).all()
    assert frame.label.shape == (H, W) and frame.normals.shape == (H, W, 3)


# Replacements for a metadata field: every wrong shape and kind.
WRONG_VALUES = {
    "scalar": np.array([[1.0]]),
    "empty": np.zeros((0, 0)),
    "4x4": np.eye(4),
    "2x5x3": np.ones((2, 5, 3)),
    "text": "hello",
    "nan": None,  # the field's own shape, filled with NaN
    "inf": None,
    "negative": None,
}


@PROPERTY
@given(field=st.sampled_from(["cls_indexes", "poses", "intrinsic_matrix", "factor_depth", "center", "bbox"]),
       change=st.sampled_from(["missing", *WRONG_VALUES]))
def test_damaged_metadata_field_is_named(pristine, tmp_path, field, change):
    root, scene = _copy(pristine, tmp_path)
    meta = _meta()
    if change == "missing":
        meta.pop(field)
    elif WRONG_VALUES[change] is None:
        fill = {"nan": np.nan, "inf": np.inf, "negative": -1.0}[change]
        meta[field] = np.full(np.shape(meta[field]), fill)
    else:
        meta[field] = WRONG_VALUES[change]
    sio.savemat(scene / "metadata.mat", {"000000": meta})
    try:
        _load(root)
    except DatasetError as exc:
        event(f"{change}: DatasetError")
        assert exc.path == str(scene / "metadata.mat")
        # A changed object count shows first as poses that do not fit it.
        allowed = {f"000000.{field}"} | ({"000000.poses"} if field == "cls_indexes" else set())
        assert exc.field in allowed, str(exc)
        return
    # center and bbox are optional and unused: only their size is checked. A scalar factor_depth is
    # a valid one. Nothing else may pass.
    harmless = (field in ("center", "bbox") and change in ("missing", "nan", "inf", "negative")) or (
        field == "factor_depth" and change == "scalar"
    )
    assert harmless, f"{field} {change} passed"


@pytest.mark.parametrize(
    ("R", "problem"),
    [
        (np.diag([1.0, 1.0, -1.0]), "not a proper rotation"),  # a reflection
        (2 * np.eye(3), "not a proper rotation"),
        (np.zeros((3, 3)), "not a proper rotation"),
        (np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), "not a proper rotation"),  # det -1 permutation
    ],
    ids=["reflection", "scaled", "zero", "swap"],
)
def test_poses_that_are_not_rotations(pristine, tmp_path, R, problem):
    root, scene = _copy(pristine, tmp_path)
    meta = _meta()
    meta["poses"][:, :3, 1] = R
    sio.savemat(scene / "metadata.mat", {"000000": meta})
    with pytest.raises(DatasetError, match=problem) as info:
        _load(root)
    assert info.value.field == "000000.poses" and "pose 1 (object 2)" in str(info.value)


def test_object_missing_from_objects_csv_and_missing_mesh(pristine, tmp_path):
    root, _ = _copy(pristine, tmp_path)
    (root / "objects.csv").write_text("1,bottle_1\n")
    with pytest.raises(DatasetError, match="object id 2 is not in") as info:
        _load(root)
    assert info.value.field == "000000.cls_indexes"
    root, _ = _copy(pristine, tmp_path)
    (root / "model" / "bowl_1" / "bowl_1.obj").unlink()
    with pytest.raises(DatasetError, match="missing mesh") as info:
        _load(root)
    assert info.value.path.endswith("bowl_1.obj")


# ---------------------------------------------------------------- generic folder


def _folder(tmp_path: Path, camera: dict) -> Path:
    folder = tmp_path / "capture"
    if folder.exists():
        shutil.rmtree(folder)
    images = _images(1)
    write_pngs(folder, "000000", {suffix: images[suffix] for suffix in ("color", "depth", "label")})
    write_json(folder / "camera.json", camera)
    return folder


K_VALUES = {
    "singular": [[30.0, 30.0, 15.5], [1.0, 1.0, 11.5], [0.0, 0.0, 1.0]],
    "nan": [[float("nan"), 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]],
    "negative": [[-30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]],
    "2x3": [[30.0, 0.0, 15.5], [0.0, 30.0, 11.5]],
    "text": "K",
    "ragged": [[30.0, 0.0], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]],
    "last-row": [[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 1.0, 1.0]],
}


@pytest.mark.parametrize("kind", sorted(K_VALUES))
def test_folder_intrinsics_are_checked_in_the_reader(tmp_path, kind):
    """Regression: a singular K passed the folder reader, and failed in the Estimator without the file's name."""
    folder = _folder(tmp_path, {"K": K_VALUES[kind], "depth_unit": 0.001, "instances": {"1": "bottle"}})
    ds = FolderDataset(folder)
    with pytest.raises(DatasetError) as info:
        ds.load(ds.refs()[0])
    assert info.value.path == str((folder / "camera.json").resolve()) and info.value.field == "K", str(info.value)


@PROPERTY
@given(suffix=st.sampled_from(("color", "depth", "label")), damage=png_damage())
def test_folder_reader_damaged_png_is_named_or_harmless(tmp_path, suffix, damage):
    kind, apply = damage
    folder = _folder(tmp_path, {"K": K.tolist(), "depth_unit": 0.001, "instances": {"1": "bottle", "2": "bowl"}})
    path = (folder / f"000000-{suffix}.png").resolve()
    apply(path)
    ds = FolderDataset(folder)
    try:
        frame = ds.load(ds.refs()[0])
    except DatasetError as exc:
        assert exc.path == str(path) or (kind == "size" and path.name in str(exc)), str(exc)
        return
    assert harmless(kind, suffix), f"{kind} damage of {path.name} was not detected"
    assert frame.rgb.shape == (H, W, 3) and frame.depth.shape == (H, W) and frame.label.shape == (H, W)
