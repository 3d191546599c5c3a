"""The Estimator end to end, through the bundled graphs.

First on a small synthetic frame made here: results, the two masks forms, given maps, stage 1
alone, and the InputError each bad argument gives. Then on generated inputs of every wrong kind
(property tests): a valid answer or a named InputError.

Each property builds a small valid frame, damages one thing (or none), and requires exactly one
of two outcomes: a FrameEstimate whose instances are finite, proper rotations with positive sizes
and which accounts for every requested instance (estimated or skipped with a reason), or an
InputError whose message starts with the argument it names. Any other exception (onnxruntime,
cv2, numpy) or a NaN fails. ``TRANSNET_ROBUSTNESS_EXAMPLES`` raises the number of examples per
property (tools/reliability_campaign.py uses it for docs/RELIABILITY.md).
"""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
from backends import RUNTIMES
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from modelfolders import copy_models, without_handle

from benchmarks.memory_bounds import measure
from transnet_infer import Estimator, FrameEstimate, InputError, TransNetError
from transnet_infer.geometry import CORNER_SIGNS

H, W = 120, 160
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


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


def test_an_instance_skipped_before_stage_two_leaves_the_others_unchanged(est, frame, monkeypatch):
    """Stage 2 gathers the points of the kept instances only: the same inputs, bit for bit, as a
    frame without the skipped one (its given depth has no valid pixel)."""
    rgb, depth, label = frame
    given = np.full((H, W), 0.85, np.float32)
    given[label == 3] = 0.0
    normals = np.zeros((H, W, 3), np.float32)
    normals[..., 2] = -1.0
    maps = {"completed_depth": given, "normals": normals}  # no stage 1: its batch is not the same
    calls = _recording(est, monkeypatch)
    both = est.estimate(rgb, depth, K, label, {3: "water_cup", 7: "container"}, **maps)
    alone = est.estimate(rgb, depth, K, label, {7: "container"}, **maps)
    assert [s.object_id for s in both.skipped] == [3] and "positive completed depth" in both.skipped[0].reason
    assert [e.object_id for e in both.instances] == [e.object_id for e in alone.instances] == [7]
    # The container's x is the handle graph's: its views too are the same either way.
    assert [stage for stage, _ in calls] == ["stage2", "handle", "stage2", "handle"]
    for (_, feeds_both), (_, feeds_alone) in ((calls[0], calls[2]), (calls[1], calls[3])):
        for name in feeds_both:
            np.testing.assert_array_equal(feeds_both[name], feeds_alone[name])
    a, b = both.instances[0], alone.instances[0]
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.size, b.size)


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


# ---------------------------------------------------------------- damaged, extreme and generated inputs

EXAMPLES = int(os.environ.get("TRANSNET_ROBUSTNESS_EXAMPLES", "25"))
PROPERTY = settings(max_examples=EXAMPLES, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
ARGUMENTS = {"rgb", "depth", "depth_unit", "K", "masks", "categories", "scores"}
CATEGORY_NAMES = ("bottle", "bowl", "container", "tableware", "water_cup", "wine_cup")


@pytest.fixture(scope="module", params=RUNTIMES)
def runtime_est(request) -> Estimator:
    backend, precision = request.param
    return Estimator(threads=1, backend=backend, precision=precision)


def intrinsics(h: int, w: int) -> np.ndarray:
    f = max(h, w) * 1.1
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def outcome(runtime_est: Estimator, args: dict, requested: set[int] | None) -> str:
    """Run estimate and check its outcome; returns "ok" or the InputError's argument."""
    try:
        result = runtime_est.estimate(**args)
    except InputError as exc:
        root = exc.argument.split("[")[0]
        assert root in ARGUMENTS, f"InputError names {exc.argument!r}, not an argument of estimate"
        assert str(exc).startswith(f"{exc.argument}: ") and exc.problem
        return exc.argument
    except TransNetError as exc:  # pragma: no cover - a failure message, not a branch
        pytest.fail(f"estimate raised {type(exc).__name__} (not InputError) on bad input: {exc}")
    assert isinstance(result, FrameEstimate)
    for e in result.instances:
        R = e.R
        assert np.all(np.isfinite(R)) and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        assert np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
        assert np.all(np.isfinite(e.t)) and np.all(np.isfinite(e.size)) and np.all(e.size > 0)
        assert np.all(np.isfinite(e.corners))
        assert 0.0 <= e.z_confidence <= 1.0 and 0.0 <= e.x_confidence <= 1.0 and np.isfinite(e.score)
    for s in result.skipped:
        assert isinstance(s.reason, str) and s.reason
    estimated = [e.object_id for e in result.instances]
    skipped = [s.object_id for s in result.skipped]
    assert not set(estimated) & set(skipped) and len(set(estimated)) == len(estimated)
    if requested is not None:
        assert set(estimated) | set(skipped) == requested, "an instance was lost"
    return "ok"


@st.composite
def frames(draw, max_side: int = 48):
    """A valid frame: image, depth (m) with holes, label image of 1..3 instances of random shapes."""
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 2.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < draw(st.sampled_from([0.0, 0.3, 0.9]))] = 0.0
    label = np.zeros((h, w), np.int32)
    n = draw(st.integers(1, 3))
    cats = {}
    for k in range(1, n + 1):
        kind = draw(st.sampled_from(["box", "pixel", "border", "full", "absent"]))
        if kind == "box":
            v0, u0 = draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))
            label[v0 : v0 + draw(st.integers(1, h)), u0 : u0 + draw(st.integers(1, w))] = k
        elif kind == "pixel":
            label[draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))] = k
        elif kind == "border":
            label[:, -1] = k
            label[0, :] = k
        elif kind == "full":
            label[:] = k
        cats[k] = draw(st.sampled_from(CATEGORY_NAMES + (1, 2, 3, 4, 5, 6)))
    # Labels present in the image but not asked for must be ignored.
    label[rng.random((h, w)) < 0.05] = 99
    args = {"rgb": rgb, "depth": depth, "K": intrinsics(h, w), "masks": label, "categories": cats}
    return args, set(cats)


# Damage of one argument: (name, function(draw, args) -> None). Each changes args in place.
def _rgb_dtype(draw, a):
    dtype = draw(st.sampled_from([np.uint16, np.float16, np.float32, np.float64, np.bool_, np.int8, object]))
    a["rgb"] = a["rgb"].astype(dtype)


def _rgb_shape(draw, a):
    rgb = a["rgb"]
    a["rgb"] = draw(st.sampled_from([rgb[..., :2], rgb[..., 0], rgb[:, :, None], rgb[1:], rgb[:, 1:],
                                     np.concatenate([rgb, rgb[..., :1]], axis=2), rgb.tolist()]))


def _views(draw, a):
    """Non-contiguous, Fortran-ordered and read-only views of valid arrays: must be accepted."""
    key = draw(st.sampled_from(["rgb", "depth", "masks", "K"]))
    x = a[key]
    view = draw(st.sampled_from(["fortran", "strided", "readonly"]))
    if view == "fortran":
        x = np.asfortranarray(x)
    elif view == "strided":
        big = np.repeat(x, 2, axis=0)  # every other row of a doubled array: the same values, strided
        x = big[::2]
    else:
        x = x.copy()
        x.setflags(write=False)
    a[key] = x


def _depth_dtype(draw, a):
    dtype = draw(st.sampled_from([np.uint8, np.uint16, np.int32, np.float16, np.float64, np.bool_, object,
                                  np.complex64]))
    d = a["depth"]
    if np.issubdtype(dtype, np.integer):
        a["depth"] = np.clip(d * 1000, 0, np.iinfo(dtype).max).astype(dtype)
        if draw(st.booleans()):
            a["depth_unit"] = 0.001
    else:
        a["depth"] = d.astype(dtype)


def _depth_invalid(draw, a):
    d = a["depth"].astype(np.float32)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    fill = draw(st.sampled_from([np.nan, np.inf, -np.inf, -0.5, 0.0, 1e30, 1e-30, 50.0]))
    frac = draw(st.sampled_from([0.2, 0.8, 1.0]))
    d[rng.random(d.shape) < frac] = fill
    a["depth"] = d


def _depth_shape(draw, a):
    d = a["depth"]
    a["depth"] = draw(st.sampled_from([d[1:], d[:, 1:], d[..., None], d.T.copy() if d.shape[0] != d.shape[1]
                                       else d[1:], d.tolist(), d[None]]))


def _depth_unit(draw, a):
    a["depth_unit"] = draw(st.sampled_from([0.0, -1.0, np.nan, np.inf, "mm", True, 1e-300, [0.001]]))


def _k_bad(draw, a):
    K = a["K"].copy()
    kind = draw(st.sampled_from(["singular", "negative", "nan", "inf", "shape", "row", "strings", "huge", "tiny",
                                 "skew", "list"]))
    if kind == "singular":
        K[1] = K[0]
        K[2] = [0, 0, 1]
    elif kind == "negative":
        K[draw(st.sampled_from([0, 1])), draw(st.sampled_from([0, 1]))] *= -1
    elif kind == "nan":
        K[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = np.nan
    elif kind == "inf":
        K[0, 2] = np.inf
    elif kind == "shape":
        K = K[:2]
    elif kind == "row":
        K[2] = [0, 0, 2]
    elif kind == "strings":
        K = np.array([["a"] * 3] * 3)
    elif kind == "huge":
        K[0, 0] = K[1, 1] = 1e200
    elif kind == "tiny":
        K[0, 0] = K[1, 1] = 1e-9
    elif kind == "skew":
        K[0, 1] = 5 * K[0, 0]
    else:
        K = K.tolist()
    a["K"] = K


def _masks_bad(draw, a):
    label = a["masks"]
    kind = draw(st.sampled_from(["float", "bool", "object", "shape", "4d", "negative", "stack", "stack-float",
                                 "uint64", "list"]))
    if kind == "float":
        a["masks"] = label.astype(np.float32)
    elif kind == "bool":
        a["masks"] = label > 0
    elif kind == "object":
        a["masks"] = label.astype(object)
    elif kind == "shape":
        a["masks"] = label[:, :-1] if label.shape[1] > 1 else label[None, None]
    elif kind == "4d":
        a["masks"] = label[None, None]
    elif kind == "negative":
        a["masks"] = -label
        a["categories"] = {-k: c for k, c in a["categories"].items()}
    elif kind == "stack":
        ids = sorted(a["categories"])
        a["masks"] = np.stack([label == k for k in ids]).astype(draw(st.sampled_from([np.bool_, np.uint8])))
        a["categories"] = [a["categories"][k] for k in ids]
    elif kind == "stack-float":
        a["masks"] = np.stack([label == k for k in sorted(a["categories"])]).astype(np.float64)
        a["categories"] = list(a["categories"].values())
    elif kind == "uint64":
        a["masks"] = label.astype(np.uint64)
    else:
        a["masks"] = label.tolist()


def _categories_bad(draw, a):
    cats = dict(a["categories"])
    key = next(iter(cats))
    kind = draw(st.sampled_from(["name", "id", "zero-id", "bool", "float", "none", "list", "str", "key-str",
                                 "key-bool", "key-zero", "numpy-id", "absent-id"]))
    if kind == "name":
        cats[key] = draw(st.sampled_from(["teapot", "Bottle", "", "water_cup_1", " bowl"]))
    elif kind == "id":
        cats[key] = draw(st.sampled_from([7, -1, 100]))
    elif kind == "zero-id":
        cats[key] = 0
    elif kind == "bool":
        cats[key] = True
    elif kind == "float":
        cats[key] = 2.0
    elif kind == "none":
        cats[key] = None
    elif kind == "list":
        cats = list(cats.values())
    elif kind == "str":
        cats = "bottle"
    elif kind == "key-str":
        cats["1"] = "bowl"
    elif kind == "key-bool":
        cats[True] = "bowl"
    elif kind == "key-zero":
        cats[0] = "bowl"
    elif kind == "numpy-id":
        cats[key] = np.int64(3)
    else:
        cats[1234] = "bowl"  # no pixel: skipped with a reason, others still estimated
    a["categories"] = cats


def _scores_bad(draw, a):
    ids = list(a["categories"])
    a["scores"] = draw(st.sampled_from([
        {k: 0.5 for k in ids}, {k: np.nan for k in ids}, {k: "high" for k in ids}, [0.5] * len(ids),
        {k: np.float32(0.25) for k in ids}, {}, {k: True for k in ids},
    ]))


DAMAGE = {
    "rgb-dtype": _rgb_dtype,
    "rgb-shape": _rgb_shape,
    "views": _views,
    "depth-dtype": _depth_dtype,
    "depth-invalid": _depth_invalid,
    "depth-shape": _depth_shape,
    "depth-unit": _depth_unit,
    "K": _k_bad,
    "masks": _masks_bad,
    "categories": _categories_bad,
    "scores": _scores_bad,
}


def _requested(args: dict, original: set[int]) -> set[int] | None:
    """The instance keys the call asks for, when they can be told from the arguments."""
    cats = args["categories"]
    if isinstance(cats, dict):
        return {k for k in cats if isinstance(k, int) and not isinstance(k, bool)}
    if isinstance(cats, list) and isinstance(args["masks"], np.ndarray) and args["masks"].ndim == 3:
        return set(range(len(cats)))
    return None


@pytest.mark.parametrize("damage", sorted(DAMAGE))
@PROPERTY
@given(data=st.data())
def test_damaged_input_gives_valid_results_or_a_named_input_error(runtime_est, damage, data):
    args, ids = data.draw(frames())
    DAMAGE[damage](data.draw, args)
    event(f"{damage}: {outcome(runtime_est, args, _requested(args, ids))}")


@PROPERTY
@given(case=frames())
def test_valid_frames_give_valid_results_for_every_instance(runtime_est, case):
    args, ids = case
    # A frame whose every depth lies outside the models' range is the one valid-looking refusal.
    result = outcome(runtime_est, args, ids)
    event(f"valid: {result}")
    assert result in ("ok", "depth")


def test_views_and_read_only_inputs_give_the_same_answer(runtime_est):
    """Non-contiguous, Fortran-order and read-only arrays are the same frame: bit-identical results."""
    rng = np.random.default_rng(5)
    h, w = 60, 80
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (h, w)).astype(np.float32)
    label = np.zeros((h, w), np.int32)
    label[10:30, 10:40], label[35:55, 45:75] = 1, 2
    cats = {1: "bowl", 2: "container"}
    ref = runtime_est.estimate(rgb, depth, intrinsics(h, w), label, cats)
    ro = [x.copy() for x in (rgb, depth, label)]
    for x in ro:
        x.setflags(write=False)
    variants = [
        (np.asfortranarray(rgb), np.asfortranarray(depth), np.asfortranarray(label)),
        (np.repeat(rgb, 2, axis=1)[:, ::2], np.repeat(depth, 2, axis=1)[:, ::2], np.repeat(label, 2, axis=1)[:, ::2]),
        tuple(ro),
    ]
    for r, d, m in variants:
        got = runtime_est.estimate(r, d, intrinsics(h, w), m, cats)
        for a, b in zip(ref.instances, got.instances, strict=True):
            assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and np.array_equal(a.size, b.size)
    assert np.array_equal(ro[1], depth)  # inputs are not written to


@pytest.mark.parametrize(("h", "w"), [(1, 1), (1, 300), (300, 1), (2160, 3840)])
def test_extreme_image_sizes(runtime_est, h, w):
    """1x1 up to 4K: a one-pixel instance, one touching the border and one covering half the image."""
    rng = np.random.default_rng(h * 7 + w)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.4, 1.5, (h, w)).astype(np.float32)
    label = np.zeros((h, w), np.uint16)
    label[: max(1, h // 2)] = 3
    label[h - 1, w - 1] = 5
    label[:, 0] = 4 if w > 1 else label[:, 0]
    cats = {3: "bowl", 4: "bottle", 5: "wine_cup"}
    args = {"rgb": rgb, "depth": depth, "K": intrinsics(h, w), "masks": label, "categories": cats}
    assert outcome(runtime_est, args, set(cats)) == "ok"


def test_degenerate_instances_are_skipped_and_the_others_still_come_back(runtime_est):
    """An empty mask, an id absent from the image and a mask without any depth are skipped with reasons."""
    rng = np.random.default_rng(1)
    h, w = 80, 100
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 0.9, np.float32)
    stack = np.zeros((3, h, w), bool)
    stack[0, 10:40, 10:40] = True
    stack[2, 50:70, 60:90] = True
    r = runtime_est.estimate(rgb, depth, intrinsics(h, w), stack, ["bowl", "bottle", "tableware"])
    assert [e.object_id for e in r.instances] == [0, 2]
    assert [(s.object_id, s.category) for s in r.skipped] == [(1, "bottle")] and "empty" in r.skipped[0].reason
    label = stack[0].astype(np.int32) + 2 * stack[2]
    r = runtime_est.estimate(rgb, depth, intrinsics(h, w), label, {1: "bowl", 2: "tableware", 9: "bottle"})
    assert [e.object_id for e in r.instances] == [1, 2]
    assert [s.object_id for s in r.skipped] == [9] and "not in the label image" in r.skipped[0].reason


def test_absurd_focal_lengths_are_refused_without_numpy_warnings(runtime_est):
    """Regression: fx = fy = 1e200 overflowed in the determinant check (RuntimeWarning, 'singular')."""
    rgb = np.zeros((8, 8, 3), np.uint8)
    depth = np.ones((8, 8), np.float32)
    for f in (1e200, 1e-200):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(InputError, match="outside the float64 range") as info:
                runtime_est.estimate(rgb, depth, [[f, 0, 4], [0, f, 4], [0, 0, 1]], np.ones((8, 8), np.int32),
                                     {1: "bowl"})
        assert info.value.argument == "K"


def test_depth_beyond_float32_is_invalid_not_inf(runtime_est):
    """Regression: float64 depth of 1e300 m became inf in the float32 working copy."""
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    depth = np.full((40, 40), 0.8)
    depth[:20] = 1e300
    label = np.zeros((40, 40), np.int32)
    label[10:30, 10:30] = 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = runtime_est.estimate(rgb, depth, intrinsics(40, 40), label, {1: "bowl"})
    assert outcome(runtime_est, {"rgb": rgb, "depth": depth, "K": intrinsics(40, 40), "masks": label,
                         "categories": {1: "bowl"}}, {1}) == "ok"
    assert len(r.instances) == 1


def test_sixty_instances_in_an_8k_frame_in_bounded_memory():
    """7680x4320 with 60 instances: every instance estimated, memory bounded by the chunk, not the count.

    Regression: each instance kept its full-size mask until the end of the call (60 x 33 MB), and
    the frame's median depth was always computed (~1 GB of temporaries); 3.4 GB peak before, now
    the inputs plus onnxruntime's arena for one chunk.
    """
    m = measure(4320, 7680, 60, chunk=4)
    assert m["estimated"] == 60 and m["finite"]
    assert m["rss_peak_mb"] - m["rss_inputs_mb"] < 900, m


def test_a_footprint_category_takes_x_from_its_points_and_keeps_the_networks_z(frame, monkeypatch, tmp_path):
    """The shipped manifest takes the container's x from its points (docs/SPEC.md §6) where no
    handle graph reads it (the bundled one does: here it is taken out): R's z is what the
    network's axes give, R's x the footprint of exactly the points stage 2 saw; with the network
    as the source, R is the network's."""
    import dataclasses

    from transnet_infer.models import Manifest
    from transnet_infer.pipeline.rotation import footprint_axis, rotation_from_axes

    rgb, depth, _ = frame
    label = np.zeros((H, W), np.int32)
    label[40:52, 30:110] = 5  # an elongated silhouette
    est = Estimator(without_handle(copy_models(tmp_path / "models")))
    assert est.manifest.category("container").x_axis == "footprint"
    calls = []
    run = est._models.run

    def record(stage, feeds, chunk):
        out = run(stage, feeds, chunk)
        calls.append((stage, {k: np.array(v) for k, v in feeds.items()}, {k: np.array(v) for k, v in out.items()}))
        return out

    monkeypatch.setattr(est._models, "run", record)
    got = est.estimate(rgb, depth, K, label, {5: "container"}).instances[0]
    _, feeds, out = calls[-1]
    network = rotation_from_axes(out["z_axis"][0], out["x_axis"][0], float(out["z_conf"][0, 0]),
                                 float(out["x_conf"][0, 0]))
    np.testing.assert_allclose(got.R[:, 2], network[:, 2], atol=1e-12)
    x = footprint_axis(feeds["xyz"][0], network[:, 2])
    np.testing.assert_allclose(got.R[:, 0], x if x @ network[:, 0] >= 0 else -x, atol=1e-12)
    _check_instance(got)

    real = Manifest.category
    monkeypatch.setattr(Manifest, "category", lambda self, key: dataclasses.replace(real(self, key), x_axis="network"))
    again = est.estimate(rgb, depth, K, label, {5: "container"}).instances[0]
    np.testing.assert_allclose(again.R, network, atol=1e-12)
    # Another category of the same frame keeps the network's z and takes no footprint: its x is
    # the handle graph's (tests/sdk/test_handle_graph.py), which runs after stage 2.
    monkeypatch.setattr(Manifest, "category", real)
    est = Estimator()
    run = est._models.run  # what record() calls from now on
    monkeypatch.setattr(est._models, "run", record)
    mug = est.estimate(rgb, depth, K, label, {5: "tableware"}).instances[0]
    (stage, _, out), (last, _, _) = calls[-2], calls[-1]
    assert (stage, last) == ("stage2", "handle")
    network = rotation_from_axes(out["z_axis"][0], out["x_axis"][0], float(out["z_conf"][0, 0]),
                                 float(out["x_conf"][0, 0]))
    np.testing.assert_allclose(mug.R[:, 2], network[:, 2], atol=1e-12)
