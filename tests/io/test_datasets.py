"""The ClearPose-layout reader on a tiny dataset written by the tests themselves.

Files are written with cv2 and scipy.io directly (not with transnet_infer.io.images), so that
the reader is checked against an independent writer.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io as sio
from builders import encode_normals, meta_fields, quaternion_matrix, write_obj, write_pngs
from hypothesis import given
from hypothesis import strategies as st

from transnet_infer.errors import DatasetError, InputError, MissingDependencyError
from transnet_infer.inputs import K_BOTTOM_ROW_TOLERANCE, check_intrinsics
from transnet_infer.io import (
    ClearPoseDataset,
    FrameRef,
    box_centred_translation,
    category_mean_sizes,
    load_obj_vertices,
    mesh_box,
    read_objects_csv,
)
from transnet_infer.io.clearpose import nearest_rotation
from transnet_infer.io.mat import parse_frame_meta

H, W = 12, 16
FACTOR = 4000.0
K = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])
OBJECTS = {1: "bottle_1", 2: "water_cup_3", 3: "beaker_1", 4: "bottle_2"}
DISTRACTOR = 9


def rotation(seed: int) -> np.ndarray:
    return quaternion_matrix(np.random.default_rng(seed).normal(size=4))


def mesh_vertices(seed: int, low, high) -> np.ndarray:
    """Points of a box [low, high] (its 8 corners plus interior points): not box-centred."""
    low, high = np.asarray(low), np.asarray(high)
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    inside = np.random.default_rng(seed).random((30, 3))
    return low + np.vstack([corners, inside]) * (high - low)


MESHES = {
    "bottle_1": mesh_vertices(1, [0.01, -0.02, 0.0], [0.08, 0.05, 0.21]),
    "water_cup_3": mesh_vertices(2, [-0.05, -0.04, 0.02], [0.03, 0.04, 0.12]),
    "bottle_2": mesh_vertices(3, [-0.03, -0.03, -0.1], [0.05, 0.05, 0.15]),
}


def frame_fields(seed: int, ids=(1, 2, 3), k_name="intrinsic_matrix") -> dict:
    poses = np.zeros((3, 4, len(ids)))
    for j in range(len(ids)):
        # Float-stored poses of real data: a rotation off by ~1e-6.
        poses[:, :3, j] = rotation(seed * 10 + j) + 1e-6 * np.random.default_rng(j).normal(size=(3, 3))
        poses[:, 3, j] = (0.1 * j - 0.1, 0.05 * j, 0.8 + 0.1 * j)
    return meta_fields(ids, poses, K, FACTOR, k_name, center=np.full((len(ids), 2), 5.0),
                       bbox=np.full((len(ids), 4), 2.0))


def write_images(scene: Path, frame_id: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    raw = rng.integers(0, 20000, (H, W)).astype(np.uint16)
    raw_true = rng.integers(1, 20000, (H, W)).astype(np.uint16)
    label = np.zeros((H, W), np.uint8)
    label[1:4, 1:5], label[5:9, 6:12], label[9:, :3], label[0, 10:] = 1, 2, 3, DISTRACTOR
    normals = rng.normal(size=(H, W, 3))
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    encoded = encode_normals(normals)
    encoded[0, 0] = 0
    write_pngs(scene, frame_id, {"color": rgb, "depth": raw, "depth_true": raw_true, "label": label,
                                 "normal_true": encoded})
    return {"rgb": rgb, "raw": raw, "raw_true": raw_true, "label": label, "normals": normals}


def make_dataset(root: Path) -> dict:
    """Two sets (natural order: set2 before set10); scene metadata.mat and per-frame -meta.mat."""
    root.mkdir(parents=True)
    (root / "objects.csv").write_text(
        "id,name\n" + "".join(f" {i} , {name}\n" for i, name in OBJECTS.items()) + "\n"
    )
    for name, vertices in MESHES.items():
        # Lines the reader must skip around the vertices: comments, materials, normals, faces.
        write_obj(root / "model" / name / f"{name}.obj", vertices,
                  ("# test mesh", "mtllib none.mtl", "vn 0 0 1", "vt 0.5 0.5", "f 1/1/1 2/1/1 3/1/1"))
    truth = {}
    for scene_name, seed in [("scene10", 20), ("scene2", 10)]:
        scene = root / "set2" / scene_name
        frames = {}
        for k, frame_id in enumerate(["000010", "000002"]):
            frames[frame_id] = frame_fields(seed + k)
            images = write_images(scene, frame_id, seed + k)
            truth[f"set2/{scene_name}/{frame_id}"] = (frames[frame_id], images)
        sio.savemat(scene / "metadata.mat", frames, do_compression=scene_name == "scene10")
    scene = root / "set10" / "scene1"
    fields = frame_fields(30, ids=(4, 2), k_name="camera_intrinsics")
    truth["set10/scene1/000000"] = (fields, write_images(scene, "000000", 30))
    sio.savemat(scene / "000000-meta.mat", fields)
    (root / "notes").mkdir()  # a folder without scenes is not a set
    return truth


@pytest.fixture
def dataset_root(tmp_path):
    root = tmp_path / "clearpose"
    truth = make_dataset(root)
    return root, truth


EXPECTED_KEYS = [
    "set2/scene2/000002",
    "set2/scene2/000010",
    "set2/scene10/000002",
    "set2/scene10/000010",
    "set10/scene1/000000",
]


# ---------------------------------------------------------------- round trip


def test_keys_in_natural_sorted_order(dataset_root):
    root, _ = dataset_root
    ds = ClearPoseDataset(root)
    assert [ref.key for ref in ds.refs()] == EXPECTED_KEYS
    assert len(ds) == 5
    assert ds.root == root.resolve()
    assert ds.objects == OBJECTS


def test_frame_round_trip(dataset_root):
    root, truth = dataset_root
    ds = ClearPoseDataset(root)
    frames = list(ds)
    assert [f.key for f in frames] == EXPECTED_KEYS
    for frame in frames:
        fields, images = truth[frame.key]
        np.testing.assert_array_equal(frame.rgb, images["rgb"])
        assert frame.depth.dtype == np.float32 and frame.depth_true.dtype == np.float32
        np.testing.assert_allclose(frame.depth, images["raw"] / FACTOR, rtol=1e-6)
        np.testing.assert_allclose(frame.depth_true, images["raw_true"] / FACTOR, rtol=1e-6)
        assert frame.depth_unit == pytest.approx(1 / FACTOR)
        np.testing.assert_array_equal(frame.K, K)
        assert frame.label.dtype == np.int32
        expected_label = images["label"].astype(np.int32)
        expected_label[expected_label == DISTRACTOR] = 0
        np.testing.assert_array_equal(frame.label, expected_label)
        assert np.abs(frame.normals[1:, 1:] - images["normals"][1:, 1:]).max() < 0.01
        assert not frame.normals[0, 0].any()

        ids = fields["cls_indexes"].ravel().astype(int).tolist()
        named = [i for i in ids if OBJECTS[i] != "beaker_1"]
        assert [inst.object_id for inst in frame.instances] == named
        assert [s[:2] for s in frame.skipped] == ([(3, "beaker_1")] if 3 in ids else [])
        for inst in frame.instances:
            j = ids.index(inst.object_id)
            R0, t0 = fields["poses"][:, :3, j], fields["poses"][:, 3, j]
            assert inst.name == OBJECTS[inst.object_id]
            assert inst.category == {"bottle_1": "bottle", "bottle_2": "bottle", "water_cup_3": "water_cup"}[
                inst.name
            ]
            np.testing.assert_allclose(inst.R.T @ inst.R, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(inst.R, R0, atol=1e-5)
            # Independent reference: pose the mesh in the camera frame, measure its box along
            # the object's axes there, and take that box's centre and extents.
            cam = MESHES[inst.name] @ R0.T + t0
            along = cam @ R0
            mid = (along.min(axis=0) + along.max(axis=0)) / 2
            np.testing.assert_allclose(inst.t, R0 @ mid, atol=1e-5)
            np.testing.assert_allclose(inst.size, along.max(axis=0) - along.min(axis=0), atol=1e-5)


def test_skipped_object_is_reported_with_a_reason(dataset_root):
    root, _ = dataset_root
    ds = ClearPoseDataset(root / "set2" / "scene2")
    frame = ds.load(ds.refs()[0])
    ((object_id, name, reason),) = frame.skipped
    assert (object_id, name) == (3, "beaker_1") and "beaker_1" in reason
    assert 3 not in [inst.object_id for inst in frame.instances]
    assert (frame.label == 3).any()  # the skipped object stays in the label image


def test_set_and_scene_entry_points(dataset_root):
    root, _ = dataset_root
    in_set = ClearPoseDataset(root / "set2")
    assert [r.key for r in in_set.refs()] == EXPECTED_KEYS[:4]
    in_scene = ClearPoseDataset(root / "set10" / "scene1", load_true=False)
    assert in_scene.root == root.resolve()
    (ref,) = in_scene.refs()
    assert ref == FrameRef("set10/scene1/000000", (root / "set10" / "scene1").resolve(), "000000")
    frame = in_scene.load(ref)
    assert frame.depth_true is None and frame.normals is None
    assert [inst.object_id for inst in frame.instances] == [4, 2]


def test_entry_points_that_are_not_datasets(dataset_root, tmp_path):
    root, _ = dataset_root
    with pytest.raises(DatasetError, match="objects.csv"):
        ClearPoseDataset(tmp_path)
    with pytest.raises(DatasetError, match="not a scene"):
        ClearPoseDataset(_mkdir(root / "set2" / "empty"))
    with pytest.raises(DatasetError, match="no scene folder"):
        ClearPoseDataset(root / "notes")
    with pytest.raises(DatasetError, match="nor a set"):
        ClearPoseDataset(root / "model")
    with pytest.raises(DatasetError, match="nor a set"):
        ClearPoseDataset(_mkdir(root / "set2" / "scene2" / "deeper"))
    with pytest.raises(DatasetError, match="not a folder"):
        ClearPoseDataset(root / "objects.csv")


def _mkdir(path: Path) -> Path:
    path.mkdir()
    return path


def test_mesh_boxes_are_cached_per_dataset(dataset_root):
    root, _ = dataset_root
    ds = ClearPoseDataset(root)
    ref = ds.refs()[0]
    ds.load(ref)
    (root / "model" / "bottle_1" / "bottle_1.obj").unlink()
    assert ds.load(ref).instances[0].name == "bottle_1"
    with pytest.raises(DatasetError, match="missing mesh"):
        ClearPoseDataset(root).load(ref)


# ---------------------------------------------------------------- metadata shapes


@pytest.mark.parametrize("squeeze_me", [False, True])
@pytest.mark.parametrize("struct_as_record", [True, False])
def test_every_scipy_struct_shape_gives_the_same_fields(tmp_path, squeeze_me, struct_as_record):
    for ids in [(1, 2, 3), (2,)]:
        path = tmp_path / "m.mat"
        fields = frame_fields(5, ids=ids)
        sio.savemat(path, {"000000": fields})
        record = sio.loadmat(path, squeeze_me=squeeze_me, struct_as_record=struct_as_record)["000000"]
        meta = parse_frame_meta(record, path, "000000.")
        np.testing.assert_array_equal(meta.object_ids, ids)
        np.testing.assert_array_equal(meta.poses, np.moveaxis(fields["poses"], 2, 0))
        np.testing.assert_array_equal(meta.K, K)
        assert meta.factor_depth == FACTOR


def test_frame_without_objects(tmp_path):
    path = tmp_path / "m.mat"
    fields = frame_fields(5, ids=())
    sio.savemat(path, {"000000": fields})
    meta = parse_frame_meta(sio.loadmat(path)["000000"], path, "")
    assert meta.object_ids.shape == (0,) and meta.poses.shape == (0, 3, 4)


# ---------------------------------------------------------------- bad data


def _rewrite_frame(root: Path, change) -> None:
    """Apply ``change(fields)`` to frame 000002 of set2/scene2 and save the scene again."""
    path = root / "set2" / "scene2" / "metadata.mat"
    data = {
        key: {name: value[0, 0][name] for name in value.dtype.names}
        for key, value in sio.loadmat(path).items()
        if not key.startswith("__")
    }
    change(data["000002"])
    sio.savemat(path, data)


def _load_first(root: Path):
    ds = ClearPoseDataset(root)
    return ds.load(ds.refs()[0])


def _scale_first_rotation(fields):
    fields["poses"][:, :3, 0] *= 1.01


def _shear_first_rotation(fields):
    fields["poses"][:, :3, 0] = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # det 1


def _set_nan_in_k(fields):
    fields["intrinsic_matrix"][0, 0] = np.nan


def _set_unknown_id(fields):
    fields["cls_indexes"][1, 0] = 7


def _wrong_pose_shape(fields):
    fields["poses"] = fields["poses"][:, :, :2]


def _zero_factor(fields):
    fields["factor_depth"] = np.array([[0.0]])


def _singular_k(fields):
    fields["intrinsic_matrix"] = np.array([[20.0, 0, 7.5], [20.0, 0, 7.5], [0, 0, 1]])


@pytest.mark.parametrize(
    ("change", "field", "message"),
    [
        (lambda f: f.pop("factor_depth"), "000002.factor_depth", "missing field"),
        (lambda f: f.pop("intrinsic_matrix"), "000002.intrinsic_matrix", "missing field"),
        (lambda f: f.pop("poses"), "000002.poses", "missing field"),
        (_scale_first_rotation, "000002.poses", "not a proper rotation"),
        (_shear_first_rotation, "000002.poses", "not a proper rotation"),
        (_set_nan_in_k, "000002.intrinsic_matrix", "non-finite"),
        (_singular_k, "000002.intrinsic_matrix", "intrinsic|singular"),
        (_set_unknown_id, "000002.cls_indexes", "object id 7 is not in"),
        (_wrong_pose_shape, "000002.poses", "3 x 4 x 3"),
        (_zero_factor, "000002.factor_depth", "> 0"),
    ],
    ids=["no-factor", "no-K", "no-poses", "scaled-R", "sheared-R", "nan-K", "singular-K", "unknown-id",
         "pose-shape", "zero-factor"],
)
def test_bad_metadata_names_file_and_field(dataset_root, change, field, message):
    root, _ = dataset_root
    _rewrite_frame(root, change)
    with pytest.raises(DatasetError, match=message) as info:
        _load_first(root)
    assert info.value.path == str((root / "set2" / "scene2" / "metadata.mat").resolve())
    assert info.value.field == field


@pytest.mark.parametrize("offset", [K_BOTTOM_ROW_TOLERANCE / 2, 10 * K_BOTTOM_ROW_TOLERANCE])
def test_k_bottom_row_follows_the_estimators_rule(dataset_root, offset):
    root, _ = dataset_root

    def nudge(fields):
        fields["intrinsic_matrix"] = fields["intrinsic_matrix"].astype(np.float64)
        fields["intrinsic_matrix"][2, 2] += offset

    _rewrite_frame(root, nudge)
    ds = ClearPoseDataset(root)
    ref = next(r for r in ds.refs() if r.key.endswith("set2/scene2/000002"))
    if offset <= K_BOTTOM_ROW_TOLERANCE:
        np.testing.assert_array_equal(ds.load(ref).K[2], [0.0, 0.0, 1.0])
        return
    with pytest.raises(DatasetError, match="bottom row") as info:
        ds.load(ref)
    assert info.value.field == "000002.intrinsic_matrix"
    with pytest.raises(InputError, match="bottom row"):
        check_intrinsics(sio.loadmat(root / "set2" / "scene2" / "metadata.mat")["000002"][0, 0]["intrinsic_matrix"])


def test_bad_per_frame_meta_names_field_without_prefix(dataset_root):
    root, _ = dataset_root
    path = root / "set10" / "scene1" / "000000-meta.mat"
    fields = frame_fields(30, ids=(4, 2), k_name="camera_intrinsics")
    fields["camera_intrinsics"][2, 2] = np.inf
    sio.savemat(path, fields)
    ds = ClearPoseDataset(path.parent)
    with pytest.raises(DatasetError) as info:
        ds.load(ds.refs()[0])
    assert info.value.field == "camera_intrinsics" and info.value.path == str(path.resolve())


def _scene2(root: Path) -> Path:
    return root / "set2" / "scene2"


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-40])


@pytest.mark.parametrize(
    ("damage", "suffix", "message"),
    [
        (_truncate, "depth", "truncated"),
        (lambda p: cv2.imwrite(str(p), np.zeros((H, W), np.uint8)), "depth", "16-bit"),
        (lambda p: cv2.imwrite(str(p), np.zeros((H + 1, W), np.uint8)), "label", "differs from the colour"),
        (lambda p: cv2.imwrite(str(p), np.zeros((H, W, 3), np.uint16)), "color", "8-bit RGB"),
        (Path.unlink, "color", "missing file"),
        (Path.unlink, "normal_true", "missing file"),
    ],
    ids=["truncated", "8-bit-depth", "size-mismatch", "16-bit-colour", "missing-colour", "missing-normals"],
)
def test_bad_images_name_the_file(dataset_root, damage, suffix, message):
    root, _ = dataset_root
    path = (_scene2(root) / f"000002-{suffix}.png").resolve()
    damage(path)
    with pytest.raises(DatasetError, match=message) as info:
        _load_first(root)
    assert info.value.path == str(path)


def test_missing_mesh_names_the_mesh(dataset_root):
    root, _ = dataset_root
    mesh = root / "model" / "water_cup_3" / "water_cup_3.obj"
    mesh.unlink()
    with pytest.raises(DatasetError, match="missing mesh") as info:
        _load_first(root)
    assert info.value.path == str(mesh.resolve())


def test_skipped_object_needs_no_mesh(dataset_root):
    root, _ = dataset_root
    assert not (root / "model" / "beaker_1").exists()
    assert _load_first(root).skipped[0][:2] == (3, "beaker_1")


def test_frame_listed_without_metadata_entry(dataset_root):
    root, _ = dataset_root
    ds = ClearPoseDataset(_scene2(root))
    with pytest.raises(DatasetError, match="no such frame") as info:
        ds.load(FrameRef("set2/scene2/000099", _scene2(root).resolve(), "000099"))
    assert info.value.field == "000099"


def test_unreadable_metadata(dataset_root):
    root, _ = dataset_root
    (_scene2(root) / "metadata.mat").write_bytes(b"MATLAB 5.0 MAT-file garbage")
    with pytest.raises(DatasetError, match="unreadable .mat") as info:
        ClearPoseDataset(_scene2(root)).refs()
    assert info.value.path.endswith("metadata.mat")


def test_matlab_v73_metadata_is_refused_by_name(dataset_root):
    root, _ = dataset_root
    header = b"MATLAB 7.3 MAT-file".ljust(116, b" ") + bytes(8) + (0x0200).to_bytes(2, "little") + b"IM"
    (_scene2(root) / "metadata.mat").write_bytes(header + bytes(512))
    with pytest.raises(DatasetError, match="v7.3"):
        ClearPoseDataset(_scene2(root)).refs()


def test_missing_scipy_is_reported_with_the_extra(dataset_root, monkeypatch):
    root, _ = dataset_root
    ds = ClearPoseDataset(root)
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    with pytest.raises(MissingDependencyError, match=r"transnet-infer\[data\]"):
        ds.refs()


def test_importing_the_package_does_not_import_scipy():
    repo = Path(__file__).resolve().parents[2]
    code = "import sys, transnet_infer.io; sys.exit('scipy' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=repo).returncode == 0


# ---------------------------------------------------------------- objects.csv


def test_objects_csv_header_whitespace_and_blank_lines(tmp_path):
    path = tmp_path / "objects.csv"
    path.write_text("\n  id , name \n1, bottle_1\n\n 12 ,wine_cup_2  \n")
    assert read_objects_csv(path) == {1: "bottle_1", 12: "wine_cup_2"}
    path.write_text("1,bottle_1\n2,bowl_1\n")
    assert read_objects_csv(path) == {1: "bottle_1", 2: "bowl_1"}


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("id,name\n1,bottle_1\nbowl_1\n", "line 3"),
        ("1,bottle_1\n2;bowl_1\n", "line 2"),
        ("1,bottle_1\nx,bowl_1\n", "line 2"),
        ("1,bottle_1\n2,\n", "line 2"),
        ("1,bottle_1\n0,bowl_1\n", "line 2"),
        ("1,bottle_1\n\n1,bowl_1\n", "line 3"),
        ("1,a,b\n", "line 1"),
    ],
)
def test_malformed_objects_csv_rows_name_the_line(tmp_path, text, line):
    path = tmp_path / "objects.csv"
    path.write_text(text)
    with pytest.raises(DatasetError) as info:
        read_objects_csv(path)
    assert info.value.field == line and info.value.path == str(path)


def test_malformed_objects_csv_stops_the_dataset(dataset_root):
    root, _ = dataset_root
    (root / "objects.csv").write_text("id,name\n1,bottle_1\n2 water_cup_3\n")
    with pytest.raises(DatasetError) as info:
        ClearPoseDataset(root)
    assert info.value.field == "line 3"


# ---------------------------------------------------------------- meshes and size priors


def test_obj_vertices_and_box(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text("# c\nv 1 2 3\nvt 0 0\nvn 0 0 1\nv -1 0.5 4 1.0\nv 0 0 0 0.1 0.2 0.3\nf 1 2 3\n")
    np.testing.assert_array_equal(load_obj_vertices(path), [[1, 2, 3], [-1, 0.5, 4], [0, 0, 0]])
    centre, extents = mesh_box(path)
    np.testing.assert_array_equal(centre, [0, 1, 2])
    np.testing.assert_array_equal(extents, [2, 2, 4])


@pytest.mark.parametrize("text", ["v 1 2\n", "v 1 2 x\n", "v 1 nan 2\n", "f 1 2 3\n"])
def test_malformed_obj(tmp_path, text):
    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\n" + text if text.startswith("v") else text)
    with pytest.raises(DatasetError, match="line 2|no vertex") as info:
        load_obj_vertices(path)
    assert info.value.path == str(path)


def test_category_mean_sizes(dataset_root):
    root, _ = dataset_root

    def extents(name):
        v = MESHES[name]
        return v.max(axis=0) - v.min(axis=0)

    sizes = category_mean_sizes(root / "set2")
    assert list(sizes) == ["bottle", "water_cup"]
    np.testing.assert_allclose(sizes["bottle"], (extents("bottle_1") + extents("bottle_2")) / 2)
    np.testing.assert_allclose(sizes["water_cup"], extents("water_cup_3"))
    subset = category_mean_sizes(root, object_ids=[4, 3])
    assert list(subset) == ["bottle"]
    np.testing.assert_allclose(subset["bottle"], extents("bottle_2"))
    with pytest.raises(InputError, match=r"\[8\]"):
        category_mean_sizes(root, object_ids=[1, 8])


# ---------------------------------------------------------------- pose geometry


quaternions = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)
points = st.tuples(*[st.floats(-1, 1)] * 3)


@given(quaternions, points, points, points)
def test_box_centred_translation_maps_the_box_centre(q, t, low, size):
    R = quaternion_matrix(q)
    low = np.asarray(low)
    high = low + np.abs(size) + 0.01
    corners = np.array(np.meshgrid(*zip(low, high, strict=True), indexing="ij")).reshape(3, -1).T
    # The mean of the posed corners is the posed box centre.
    expected = (corners @ R.T + np.asarray(t)).mean(axis=0)
    np.testing.assert_allclose(box_centred_translation(R, t, (low + high) / 2), expected, atol=1e-12)


@given(quaternions, st.integers(0, 2**32 - 1))
def test_nearest_rotation_of_a_noisy_rotation(q, seed):
    R = quaternion_matrix(q)
    noisy = R + 1e-4 * np.random.default_rng(seed).normal(size=(3, 3))
    fixed = nearest_rotation(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-12)
    assert np.linalg.det(fixed) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(fixed - R).max() < 1e-3
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)
