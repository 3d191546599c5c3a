"""End to end: the Estimator on a small synthetic frame made here, through the bundled graphs."""

import json

import numpy as np
import pytest

from transnet_infer import Estimator, InputError
from transnet_infer.geometry import CORNER_SIGNS

H, W = 120, 160
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def est():
    return Estimator()


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[:H, :W]
    depth = (0.8 + 0.001 * v).astype(np.float32)  # a tilted table
    label = np.zeros((H, W), np.int32)
    label[(u - 50) ** 2 + (v - 60) ** 2 < 15**2] = 3
    label[20:50, 100:130] = 7
    depth[label == 3] = 0.0  # glass: the sensor returns nothing
    depth[label == 7] -= 0.05
    return rgb, depth, label


def _check_instance(e):
    R = e.R
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
    assert np.all(np.isfinite(e.t)) and np.all(np.isfinite(e.size)) and np.all(e.size > 0)
    assert 0 < e.z_confidence < 1 and 0 < e.x_confidence < 1
    assert e.corners.shape == (8, 3)
    # Independent check of the corners: back in the object frame they are the signed half extents.
    local = (e.corners - e.t) @ R
    assert np.allclose(local, CORNER_SIGNS * e.size / 2, atol=1e-9)


def test_label_image_end_to_end(est, frame):
    rgb, depth, label = frame
    r = est.estimate(rgb, depth, K, label, {3: "water_cup", 7: "container"})
    assert [e.object_id for e in r.instances] == [3, 7]
    assert [e.category for e in r.instances] == ["water_cup", "container"]
    for e in r.instances:
        _check_instance(e)
    assert r.skipped == ()
    for part in ("crop", "stage1", "points", "stage2", "rotation", "total"):
        assert r.timings[part] >= 0
    line = json.loads(json.dumps(r.to_dict(frame="s/scene/000000")))
    assert line["frame"] == "s/scene/000000"
    obj = line["objects"][0]
    assert set(obj) >= {"object_id", "category", "R", "t", "size", "score"}
    assert np.allclose(obj["R"], r.instances[0].R) and obj["score"] == 1.0


def test_results_are_deterministic_and_read_only(est, frame):
    rgb, depth, label = frame
    a = est.estimate(rgb, depth, K, label, {3: 5, 7: 3})
    b = est.estimate(rgb, depth, K, label, {7: "container", 3: "water_cup"})
    for x, y in zip(a.instances, sorted(b.instances, key=lambda e: e.object_id), strict=True):
        assert np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t) and np.array_equal(x.size, y.size)
    with pytest.raises(ValueError):
        a.instances[0].t[0] = 1.0


def test_seed_changes_the_sample(frame):
    rgb, depth, label = frame
    a = Estimator(seed=0, num_points=64).estimate(rgb, depth, K, label, {7: "container"})
    b = Estimator(seed=1, num_points=64).estimate(rgb, depth, K, label, {7: "container"})
    assert not np.array_equal(a.instances[0].t, b.instances[0].t)


def test_uint16_depth_with_unit_equals_metres(est, frame):
    rgb, depth, label = frame
    raw = np.round(depth * 1000).astype(np.uint16)
    a = est.estimate(rgb, raw, K, label, {7: "container"}, depth_unit=0.001)
    b = est.estimate(rgb, raw.astype(np.float32) / 1000, K, label, {7: "container"})
    assert np.allclose(a.instances[0].t, b.instances[0].t, atol=1e-6)


def test_mask_stack_and_skips(est, frame):
    rgb, depth, label = frame
    stack = np.stack([label == 3, np.zeros_like(label, bool), label == 7])
    r = est.estimate(rgb, depth, K, stack, ["water_cup", "bowl", "container"], scores=[0.9, 0.5, 0.8])
    assert [e.object_id for e in r.instances] == [0, 2]
    assert [e.score for e in r.instances] == [0.9, 0.8]
    assert [(s.object_id, s.reason) for s in r.skipped] == [(1, "empty mask")]
    for e in r.instances:
        _check_instance(e)


def test_label_id_absent_is_skipped(est, frame):
    rgb, depth, label = frame
    r = est.estimate(rgb, depth, K, label, {3: "water_cup", 9: "bowl"})
    assert [e.object_id for e in r.instances] == [3]
    assert r.skipped[0].object_id == 9 and "empty mask" in r.skipped[0].reason


@pytest.mark.parametrize(
    ("change", "argument"),
    [
        (lambda a: a.update(rgb=a["rgb"][:, :-1]), "depth"),
        (lambda a: a.update(rgb=a["rgb"].astype(np.float32)), "rgb"),
        (lambda a: a.update(rgb=a["rgb"][..., 0]), "rgb"),
        (lambda a: a.update(depth=np.zeros((H, W), np.float32)), "depth"),
        (lambda a: a.update(depth=np.full((H, W), np.nan, np.float32)), "depth"),
        (lambda a: a.update(depth=a["depth"].astype(bool)), "depth"),
        (lambda a: a.update(depth=(a["depth"] * 1000).astype(np.uint16)), "depth_unit"),
        (lambda a: a.update(depth_unit=-1.0), "depth_unit"),
        (lambda a: a.update(K=np.eye(2)), "K"),
        (lambda a: a.update(K=np.where(np.eye(3) > 0, np.inf, 0.0)), "K"),
        (lambda a: a.update(K=-K), "K"),
        (lambda a: a.update(masks=a["masks"][:-1]), "masks"),
        (lambda a: a.update(masks=a["masks"].astype(np.float32)), "masks"),
        (lambda a: a.update(categories={3: "teapot"}), "categories[3]"),
        (lambda a: a.update(categories={3: 17}), "categories[3]"),
        (lambda a: a.update(categories=["water_cup"]), "categories"),
        (lambda a: a.update(categories={0: "bowl"}), "categories"),
        (lambda a: a.update(scores={3: float("nan")}), "scores[3]"),
    ],
)
def test_invalid_inputs_name_the_argument(est, frame, change, argument):
    rgb, depth, label = frame
    args = {"rgb": rgb, "depth": depth, "K": K, "masks": label, "categories": {3: "water_cup"}}
    change(args)
    depth_unit = args.pop("depth_unit", None)
    scores = args.pop("scores", None)
    with pytest.raises(InputError) as info:
        est.estimate(**args, depth_unit=depth_unit, scores=scores)
    assert info.value.argument == argument, str(info.value)


@pytest.mark.parametrize("kwargs", [{"num_points": 0}, {"seed": -1}, {"chunk_size": 0}, {"num_points": 2.5}])
def test_invalid_constructor_arguments(kwargs):
    with pytest.raises(InputError):
        Estimator(**kwargs)


def test_chunking_gives_the_same_answer(frame):
    rgb, depth, label = frame
    cats = {3: "water_cup", 7: "container"}
    a = Estimator(chunk_size=1).estimate(rgb, depth, K, label, cats)
    b = Estimator(chunk_size=16).estimate(rgb, depth, K, label, cats)
    for x, y in zip(a.instances, b.instances, strict=True):
        assert np.allclose(x.R, y.R, atol=1e-5) and np.allclose(x.t, y.t, atol=1e-6)


def _recording(est, monkeypatch) -> list[tuple[str, dict]]:
    calls = []
    run = est._models.run

    def record(stage, feeds, chunk):
        calls.append((stage, {k: np.array(v) for k, v in feeds.items()}))
        return run(stage, feeds, chunk)

    monkeypatch.setattr(est._models, "run", record)
    return calls


def test_given_maps_replace_stage_one(frame, monkeypatch):
    """Both maps given: stage 1 is not run and the points carry exactly the given depth and normals."""
    est = Estimator()
    rgb, depth, label = frame
    z0, n0 = 0.9, np.array([0.6, 0.0, -0.8], np.float32)
    given_depth = np.full((H, W), z0, np.float32)
    given_depth[:, :5] = np.nan  # invalid values are allowed, not sampled
    normals = np.broadcast_to(n0, (H, W, 3)).copy()
    calls = _recording(est, monkeypatch)
    r = est.estimate(rgb, depth, K, label, {3: "water_cup"}, completed_depth=given_depth, normals=normals)
    assert [stage for stage, _ in calls] == ["stage2"]
    pts = calls[0][1]["points"][0]
    assert np.allclose(pts[:, 3], z0) and np.allclose(pts[:, 4:7], n0, atol=1e-6)  # n0 faces the camera
    _check_instance(r.instances[0])


def test_one_given_map_keeps_the_other_from_stage_one(est, frame, monkeypatch):
    rgb, depth, label = frame
    calls = _recording(est, monkeypatch)
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    est.estimate(rgb, depth, K, label, {3: "water_cup"}, normals=normals)
    assert [stage for stage, _ in calls] == ["stage1", "stage2"]
    pts = calls[1][1]["points"][0]
    assert np.allclose(pts[:, 4:7], [0, 0, -1])
    inside = label == 3
    assert not np.allclose(pts[:, 3], pts[0, 3])  # the completed depth varies; a given constant would not
    assert np.all(pts[:, 3] > 0) and inside.any()


def test_given_maps_with_no_valid_pixel_skip_the_instance(est, frame):
    rgb, depth, label = frame
    normals = np.zeros((H, W, 3), np.float32)  # unannotated everywhere
    r = est.estimate(rgb, depth, K, label, {3: "water_cup", 7: "container"}, normals=normals)
    assert r.instances == () and {s.object_id for s in r.skipped} == {3, 7}


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"completed_depth": np.ones((H, W - 1), np.float32)}, "completed_depth"),
        ({"completed_depth": np.zeros((H, W), np.float32)}, "completed_depth"),
        ({"completed_depth": np.ones((H, W), np.uint16)}, "completed_depth"),
        ({"normals": np.ones((H, W), np.float32)}, "normals"),
        ({"normals": np.ones((H, W, 3), np.int32)}, "normals"),
        ({"normals": [[0, 0, 1]]}, "normals"),
    ],
)
def test_bad_given_maps_name_the_argument(est, frame, kwargs, argument):
    rgb, depth, label = frame
    with pytest.raises(InputError) as info:
        est.estimate(rgb, depth, K, label, {3: "water_cup"}, **kwargs)
    assert info.value.argument == argument, str(info.value)


def test_stage1_patches_are_what_stage_two_samples(frame, monkeypatch):
    est = Estimator()
    rgb, depth, label = frame
    patches, skipped = est.stage1(rgb, depth, label, {3: "water_cup", 7: "container", 9: "bowl"})
    assert [p.object_id for p in patches] == [3, 7] and [s.object_id for s in skipped] == [9]
    p = est.manifest.patch_size
    for patch in patches:
        assert patch.mask.shape == patch.raw_depth.shape == patch.completed_depth.shape == (p, p)
        assert patch.normals.shape == (p, p, 3) and not patch.normals.flags.writeable
        assert np.allclose(np.linalg.norm(patch.normals, axis=-1), 1.0, atol=1e-4)
        assert np.all(patch.completed_depth[patch.mask] > 0)
        # The mask patch covers the instance: its pixel count scales with the crop's zoom.
        covered = patch.mask.sum() * patch.box.scale**2
        assert abs(covered - (label == patch.object_id).sum()) < 0.1 * covered
    assert np.all(patches[0].raw_depth[patches[0].mask] == 0)  # the glass returned no depth
    calls = _recording(est, monkeypatch)
    est.estimate(rgb, depth, K, label, {3: "water_cup", 7: "container"})
    sampled = calls[1][1]["points"]
    for i, patch in enumerate(patches):
        assert np.isin(sampled[i, :, 3], patch.completed_depth[patch.mask]).all()
