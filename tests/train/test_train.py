"""Training pipeline (export/train): augmentation, patches, overfitting, exact resume, stage-2
targets, feature variants, and the one-command recipe on a tiny rendered set."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")
pytest.importorskip("mitsuba", reason="needs the 'synth' extra: pip install '.[synth]'")

import torch  # noqa: E402

from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net  # noqa: E402
from export.nets.point_inputs import MaskedStage2, feature_mask, masked_for_export  # noqa: E402
from export.quantize import main as quantize_main  # noqa: E402
from export.synth.__main__ import main as synth_main  # noqa: E402
from export.train import stage1 as s1  # noqa: E402
from export.train import stage2 as s2  # noqa: E402
from export.train.__main__ import EXIT_STOPPED  # noqa: E402
from export.train.__main__ import main as train_main  # noqa: E402
from export.train.augment import AugmentConfig, color_jitter, crop_jitter, degrade, depth_dropout, mask_noise  # noqa: E402
from export.train.data import (  # noqa: E402
    CacheSettings,
    NormConstants,
    PatchDataset,
    PatchGeometry,
    build_instance_cache,
    load_windows,
    resolve_split,
)
from export.train.loop import Budget, read_log, resume_records  # noqa: E402
from export.train.recipe import RecipeConfig  # noqa: E402
from export.train.recipe import _stage1_settings as _recipe_stage1_settings  # noqa: E402
from export.train.validation import choose_val_objects  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402
from transnet_infer.errors import InputError, ModelError  # noqa: E402
from transnet_infer.evaluation.plots import CURVES  # noqa: E402
from transnet_infer.io import ClearPoseDataset, category_mean_sizes  # noqa: E402
from transnet_infer.models import ModelSet, default_model_dir  # noqa: E402
from transnet_infer.pipeline.crop import box_from_mask, crop_instance  # noqa: E402

P = 32
TINY_STAGE2 = {"dim": 32, "blocks": 1, "heads": 2, "ffn_mult": 2, "global_dim": 32, "decoder_dim": 32}
GCN_NARROW = {"widths": [[8, 8], [16, 16], [24]], "neighbours": 4, "supports": 3, "pool_neighbours": 2,
              "pool_stride": 2, "decoder_dim": 16}
SYNTH_ARGS = ["--split", "both", "--scenes", "6", "--test-scenes", "1", "--frames", "2", "--seed", "3",
              "--width", "96", "--height", "72", "--spp", "2", "--workers", "1", "--train-instances", "2",
              "--test-instances", "1", "--no-progress"]


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """A tiny rendered set (96 x 72, 2 spp) and its training instance cache."""
    # One thread: on the shared 2-core CI machine two OpenMP threads mostly spin-wait.
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("synth")
    assert synth_main(["--out", str(root), *SYNTH_ARGS]) == 0
    cache = tmp_path_factory.mktemp("cache")
    build_instance_cache(root, resolve_split(root, "train"), cache, CacheSettings(min_mask_px=8))
    windows = load_windows(cache)
    assert {w.category for w in windows} == {c.name for c in CATEGORIES}
    return root, windows


# ---------------------------------------------------------------- augmentation


def test_augmentations_keep_shapes_dtypes_and_are_seeded(tiny):
    _, windows = tiny
    w = max(windows, key=lambda w: w.mask.sum())
    cfg = replace(AugmentConfig(), mask_noise=1.0, depth_dropout=1.0)
    depth = w.depth_raw.astype(np.float32) * 1e-3
    outs = []
    for seed in (1, 1, 2):
        rng = np.random.default_rng(seed)
        outs.append((color_jitter(w.rgb, cfg, rng), mask_noise(w.mask, cfg, rng), crop_jitter(cfg, rng),
                     depth_dropout(depth, cfg, rng)))
    rgb, mask, jit, d = outs[0]
    assert rgb.shape == w.rgb.shape and rgb.dtype == np.uint8
    assert mask.shape == w.mask.shape and mask.dtype == bool and mask.any()
    assert len(jit) == 3 and d.shape == depth.shape and d.dtype == depth.dtype
    assert (d != depth).any() and set(np.unique(d[d != depth])) == {0.0}  # dropout only makes holes
    for a, b in zip(outs[0], outs[1], strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(outs[0][0], outs[2][0])
    assert not np.array_equal(outs[0][3], outs[2][3])


def test_degrade_blurs_and_adds_noise_seeded():
    rgb = np.zeros((32, 32, 3), np.uint8)
    rgb[:, 16:] = 200  # a vertical edge
    sharp = replace(AugmentConfig.off(), pixel_noise=4.0)
    blurry = replace(AugmentConfig.off(), blur=1.0, blur_sigma=1.5)
    a = degrade(rgb, sharp, np.random.default_rng(3))
    np.testing.assert_array_equal(a, degrade(rgb, sharp, np.random.default_rng(3)))
    assert a.dtype == np.uint8 and a.shape == rgb.shape
    assert 0 < np.abs(a.astype(int) - rgb).mean() < 6  # noise, no blur: the edge stays
    b = degrade(rgb, blurry, np.random.default_rng(3))
    assert 0 < b[0, 15, 0] < 200 and 0 < b[0, 16, 0] < 200  # the edge is smeared
    np.testing.assert_array_equal(degrade(rgb, AugmentConfig.off(), np.random.default_rng(0)), rgb)


def test_mask_noise_erodes_dilates_and_punches_holes():
    mask = np.zeros((60, 60), bool)
    mask[15:45, 20:40] = True
    erode = replace(AugmentConfig.off(), mask_noise=1.0, mask_erode_px=2)
    dilate = replace(AugmentConfig.off(), mask_noise=1.0, mask_dilate_px=2)
    holes = replace(AugmentConfig.off(), mask_noise=1.0, mask_holes=3, hole_radius=0.2)
    seen = {"erode": False, "dilate": False, "holes": False}
    for seed in range(30):
        e = mask_noise(mask, erode, np.random.default_rng(seed))
        d = mask_noise(mask, dilate, np.random.default_rng(seed))
        h = mask_noise(mask, holes, np.random.default_rng(seed))
        assert not (e & ~mask).any() and not (mask & ~d).any() and not (h & ~mask).any()
        seen["erode"] |= e.sum() < mask.sum()
        seen["dilate"] |= d.sum() > mask.sum()
        # a hole is interior: the bounding box of the mask is unchanged by holes alone ...
        seen["holes"] |= h.sum() < mask.sum()
    assert all(seen.values())
    assert np.array_equal(mask_noise(mask, AugmentConfig.off(), np.random.default_rng(0)), mask)


def test_unaugmented_patch_equals_the_runtime_crop_of_the_full_frame(tiny):
    """Cropping the cached window gives exactly the Estimator's crop of the whole frame."""
    root, windows = tiny
    ds = PatchDataset(windows, PatchGeometry(P), AugmentConfig.off(), seed=0)
    data = ClearPoseDataset(root)
    frames = {r.key: r for r in data.refs()}
    for item in (0, len(windows) // 2, len(windows) - 1):
        w = windows[item]
        frame = data.load(frames[w.key])
        mask = frame.label == w.object_id
        box = box_from_mask(mask, 1.2, 16, P)
        rgb, depth, m = crop_instance(frame.rgb, frame.depth, mask, box)
        patch = ds.patch(epoch=5, item=item)
        np.testing.assert_array_equal(patch.rgb, rgb)
        np.testing.assert_array_equal(patch.depth, depth)
        np.testing.assert_array_equal(patch.mask, m)
        np.testing.assert_array_equal(patch.true_mask, m)
        # the window's K maps its pixels to the same rays as the frame's K maps the frame's
        x0, y0 = w.origin
        np.testing.assert_allclose(patch.box.cx + x0, box.cx)
        np.testing.assert_allclose(w.K[:2, 2] + (x0, y0), frame.K[:2, 2])


def test_augmented_patches_are_pure_functions_of_seed_epoch_item(tiny):
    _, windows = tiny
    ds = PatchDataset(windows, PatchGeometry(P), AugmentConfig(), seed=4)
    a, b, c = ds.patch(2, 3), ds.patch(2, 3), ds.patch(3, 3)
    for name in ("rgb", "depth", "mask", "depth_true"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.box != c.box
    assert a.rgb.shape == (P, P, 3) and a.rgb.dtype == np.uint8 and a.depth.dtype == np.float32
    assert a.normals_true.shape == (P, P, 3) and a.true_mask.dtype == bool


# ---------------------------------------------------------------- trainings


def _stage1_settings(net: str, **kw) -> s1.Stage1Settings:
    return replace(s1.DEFAULTS[net], width=4, batch_size=4, checkpoint_every=3, **kw)


def _first_last(log):
    losses = [r["loss"] for r in log]
    return np.mean(losses[:3]), np.mean(losses[-3:])


@pytest.mark.parametrize("net", s1.NETS)
def test_stage1_overfits_a_fixed_batch(tiny, tmp_path, net):
    _, windows = tiny
    ds = PatchDataset(windows[:4], PatchGeometry(P), AugmentConfig.off(), seed=0)
    settings = _stage1_settings(net, epochs=30, lr=1e-2, milestones=())
    out = s1.train_stage1(tmp_path, ds, settings, NormConstants(), Budget(None), {"test": 1})
    assert out.finished and out.step == 30
    first, last = _first_last(read_log(tmp_path / "log.jsonl"))
    assert last < 0.5 * first, (first, last)
    assert s1.load_net(tmp_path / s1.NET_FILE, net).config["width"] == 4


def _first_records(tiny, tmp_path, net: str, **weights) -> dict[float, dict]:
    """The first logged step of a one-epoch training per value of one loss weight (same init and batch)."""
    (name, values), = weights.items()
    _, windows = tiny
    ds = PatchDataset(windows[:4], PatchGeometry(P), AugmentConfig.off(), seed=0)
    records = {}
    for w in values:
        out = tmp_path / str(w)
        s1.train_stage1(out, ds, _stage1_settings(net, epochs=1, **{name: w}), NormConstants(), Budget(None),
                        {"test": 1})
        records[w] = read_log(out / "log.jsonl")[0]
    return records


def test_normal_object_weight_is_a_normals_setting_that_reaches_the_loss(tiny, tmp_path):
    with pytest.raises(InputError, match="object_weight"):
        _stage1_settings("depth", object_weight=2.0)
    with pytest.raises(InputError, match="object_weight"):
        _stage1_settings("normals", object_weight=0.0)
    records = _first_records(tiny, tmp_path, "normals", object_weight=(1.0, 8.0))
    assert records[8.0]["loss"] != pytest.approx(records[1.0]["loss"], rel=1e-3)  # only the weighting differs
    config = RecipeConfig(normals_object_weight=3.0)
    assert _recipe_stage1_settings(config, "normals").object_weight == 3.0
    assert _recipe_stage1_settings(config, "depth").object_weight == 1.0


def test_depth_smooth_weight_is_a_depth_setting_that_reaches_the_loss(tiny, tmp_path):
    with pytest.raises(InputError, match="smooth_weight"):
        _stage1_settings("normals", smooth_weight=0.01)
    with pytest.raises(InputError, match="smooth_weight"):
        _stage1_settings("depth", smooth_weight=-1.0)
    records = _first_records(tiny, tmp_path, "depth", smooth_weight=(0.0, 0.5))
    # The total is the MSE plus the weighted shape term, as logged.
    for w, r in records.items():
        assert r["loss"] == pytest.approx(r["mse"] + w * r["smooth"], rel=1e-4)
    assert records[0.5]["smooth"] > 0
    config = RecipeConfig(depth_smooth_weight=0.02)
    assert _recipe_stage1_settings(config, "depth").smooth_weight == 0.02
    assert _recipe_stage1_settings(config, "normals").smooth_weight == s1.DEFAULTS["normals"].smooth_weight


def test_depth_relief_weight_is_a_depth_setting_that_reaches_the_loss(tiny, tmp_path):
    with pytest.raises(InputError, match="relief_weight"):
        _stage1_settings("normals", relief_weight=1.0)
    with pytest.raises(InputError, match="relief_weight"):
        _stage1_settings("depth", relief_weight=float("nan"))
    records = _first_records(tiny, tmp_path, "depth", relief_weight=(0.0, 3.0))
    for w, r in records.items():
        assert r["loss"] == pytest.approx(r["mse"] + s1.DEFAULTS["depth"].smooth_weight * r["smooth"]
                                          + w * r["relief"], rel=1e-4)
    assert 0 < records[3.0]["relief"] <= records[3.0]["mse"]  # the MSE less the squared mean errors
    config = RecipeConfig(depth_relief_weight=2.0)
    assert _recipe_stage1_settings(config, "depth").relief_weight == 2.0
    assert _recipe_stage1_settings(config, "normals").relief_weight == 0.0


def test_resume_after_a_crash_repeats_the_same_losses(tiny, tmp_path):
    _, windows = tiny
    ds = PatchDataset(windows[:8], PatchGeometry(P), AugmentConfig(), seed=1)
    settings = _stage1_settings("depth", epochs=5)  # 2 steps per epoch, checkpoints at 3, 6, 9 and epoch ends
    straight = tmp_path / "straight"
    s1.train_stage1(straight, ds, settings, NormConstants(), Budget(None), {"test": 1})

    class Crash(Exception):
        pass

    calls = {"n": 0}
    original = ds.patches

    def crashing(epoch, items):
        calls["n"] += 1
        if calls["n"] == 6:  # a kill in step 6; the last checkpoint is step 4 (an epoch end)
            raise Crash
        return original(epoch, items)

    broken = tmp_path / "broken"
    ds.patches = crashing
    with pytest.raises(Crash):
        s1.train_stage1(broken, ds, settings, NormConstants(), Budget(None), {"test": 1})
    ds.patches = original
    assert [r["step"] for r in read_log(broken / "log.jsonl")] == [1, 2, 3, 4, 5]
    part = s1.train_stage1(broken, ds, settings, NormConstants(), Budget(None), {"test": 1}, max_steps=2)
    assert not part.finished and part.step == 6  # resumed from the checkpoint of step 4
    s1.train_stage1(broken, ds, settings, NormConstants(), Budget(None), {"test": 1})
    a, b = read_log(straight / "log.jsonl"), read_log(broken / "log.jsonl")
    assert [r["step"] for r in b] == list(range(1, 11))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    na, nb = (s1.load_net(d / s1.NET_FILE, "depth").state_dict() for d in (straight, broken))
    assert all(torch.equal(na[k], nb[k]) for k in na)
    s1.train_stage1(tmp_path / "x", ds, settings, NormConstants(), Budget(None), {"test": 1}, max_steps=1)
    with pytest.raises(InputError, match="other settings"):
        s1.train_stage1(tmp_path / "x", ds, replace(settings, lr=5e-4), NormConstants(), Budget(None), {"test": 1})


@pytest.mark.parametrize("net", s1.NETS)
def test_fine_tuning_starts_from_the_shipped_function_in_train_mode(net):
    settings = replace(s1.DEFAULTS[net], init=str(default_model_dir()))
    model = s1.build_net(settings).train()
    rng = np.random.default_rng(3)
    rgb = rng.standard_normal((2, 3, 128, 128)).astype(np.float32)
    depth = rng.uniform(0.1, 0.9, (2, 1, 128, 128)).astype(np.float32)
    outputs = ModelSet(threads=1).run("stage1", {"rgb": rgb, "depth": depth}, 16)
    ref = outputs["depth_out" if net == "depth" else "normals"]
    args = (torch.from_numpy(rgb), torch.from_numpy(depth))[:2 if net == "depth" else 1]
    with torch.no_grad():
        got = model(*args)
        # What the frozen statistics prevent: the folded net in train mode re-normalises per batch.
        drifted = s1.trained_net(model).train()(*args)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-4, atol=1e-4)
    assert np.abs(drifted.numpy() - ref).max() > 1e-2


def test_fine_tuning_trains_and_saves_a_plain_net(tiny, tmp_path):
    _, windows = tiny
    ds = PatchDataset(windows[:8], PatchGeometry(P), AugmentConfig.off(), seed=0)
    settings = replace(s1.DEFAULTS["normals"], epochs=2, batch_size=4, init=str(default_model_dir()))
    out = s1.train_stage1(tmp_path, ds, settings, NormConstants(), Budget(None), {"test": 1})
    assert out.finished and out.step == 4
    tuned = s1.load_net(tmp_path / s1.NET_FILE, "normals")
    start = s1.trained_net(s1.build_net(settings)).state_dict()
    assert tuned.config == NormalNet().config
    moved = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start[k])]
    assert moved and not any("running" in k for k in moved), moved
    with pytest.raises(InputError, match="width"):
        s1.build_net(replace(settings, width=8))
    with pytest.raises(ModelError, match="missing.pt: cannot read"):
        s1.build_net(replace(settings, init=str(tmp_path / "missing.pt")))



def test_zero_epochs_keeps_the_init_net_unchanged(tiny, tmp_path):
    _, windows = tiny
    ds = PatchDataset(windows[:8], PatchGeometry(P), AugmentConfig.off(), seed=0)
    settings = replace(s1.DEFAULTS["depth"], epochs=0, init=str(default_model_dir()))
    out = s1.train_stage1(tmp_path, ds, settings, NormConstants(), Budget(None), {"test": 1})
    assert out.finished and out.step == 0 and not (tmp_path / "log.jsonl").exists()
    kept = s1.load_net(tmp_path / s1.NET_FILE, "depth").state_dict()
    start = s1.trained_net(s1.build_net(settings)).state_dict()
    assert kept.keys() == start.keys() and all(torch.equal(kept[k], start[k]) for k in kept)
    with pytest.raises(InputError, match="no init"):
        replace(settings, init=None)

@pytest.fixture(scope="module")
def stage2_inputs(tiny, tmp_path_factory):
    root, windows = tiny
    torch.manual_seed(0)
    stage1 = Stage1Net(DepthNet(width=4), NormalNet(width=4)).eval()
    out = tmp_path_factory.mktemp("stage2_inputs")
    ds = PatchDataset(windows, PatchGeometry(P), AugmentConfig(), seed=2)
    assert s2.precompute_inputs(windows, stage1, out, ds, NormConstants(), views=2, chunk=16)
    ids = sorted({w.object_id for w in windows})
    sizes = {k: v.tolist() for k, v in category_mean_sizes(root, object_ids=ids).items()}
    return out, sizes, windows


def test_ground_truth_inputs_are_the_patches_true_depth_and_normals(tiny, tmp_path):
    _, windows = tiny
    ds = PatchDataset(windows[:5], PatchGeometry(P), AugmentConfig(), seed=4)
    assert s2.precompute_inputs(windows[:5], None, tmp_path, ds, NormConstants(), views=2, chunk=3,
                                source="ground_truth")
    chunk = tmp_path / "v01_0000003"
    for j, item in enumerate((3, 4)):
        patch = ds.patch(1, item)
        np.testing.assert_array_equal(np.load(chunk / "depth.npy")[j], patch.depth_true)
        np.testing.assert_array_equal(np.load(chunk / "normals.npy")[j], patch.normals_true)
    with pytest.raises(InputError, match="stage2_inputs"):
        s2.precompute_inputs(windows[:1], None, tmp_path / "x", ds, NormConstants(), views=1, source="gt")
    assert s2.variant_suffix("no_normals", "ground_truth") == "_no_normals_gt"
    assert s2.variant_suffix("full", "estimated") == ""


def test_stage2_targets_reconstruct_the_pose(stage2_inputs):
    """Independent check: t0 by back-projecting the sampled pixels with inv(K); then
    t0 + t_res, mean + s_res and [x, z x x, z] give back the instance's t, size and R."""
    out, sizes, windows = stage2_inputs
    ds = s2.PointCloudDataset(out, sizes, num_points=40, seed=0, patch_size=P)
    (points, xyz, onehot), targets = ds.batch(epoch=1, items=[0, 3, len(ds) - 1])
    for b, item in enumerate([0, 3, len(ds) - 1]):
        k, j = ds.items[item]
        a = ds.arrays[k]
        s = ds.sample(1, item)
        w = windows[int(a["window"][j])]
        cat = CATEGORIES[int(np.argmax(onehot[b]))]
        assert cat.name == w.category
        # independent back-projection of the sampled pixels
        depth = points[b, :, 3].numpy().astype(np.float64)
        rays = points[b, :, 7:10].numpy().astype(np.float64)
        cx, cy, side = a["box"][j]
        step = side / P
        grid_u = cx - side / 2 + (np.arange(P) + 0.5) * step
        grid_v = cy - side / 2 + (np.arange(P) + 0.5) * step
        d_full = np.asarray(a["depth"][j], np.float64)
        pts = depth[:, None] * rays / rays[:, 2:3]  # z-depth times K^-1 [u, v, 1] (z component 1)
        t0 = pts.mean(axis=0)
        np.testing.assert_allclose(t0, s["t0"], atol=1e-5)
        np.testing.assert_allclose(targets.t_res[b] + t0, w.t, atol=1e-5)
        np.testing.assert_allclose(targets.s_res[b] + sizes[w.category], w.size, atol=1e-9)
        z, x = targets.z_axis[b], targets.x_axis[b]
        np.testing.assert_allclose(np.column_stack([x, np.cross(z, x), z]), w.R, atol=1e-9)
        # every sampled depth is a completed depth of a pixel inside the crop mask
        inside = d_full[np.asarray(a["mask"][j])]
        assert np.isin(depth.astype(np.float32), inside.astype(np.float32)).all()
        # rays are those of patch pixel centres: u from the ray through inv(K)
        uv = (a["K"][j] @ (rays / rays[:, 2:3]).T).T
        col = (uv[:, 0] - grid_u[0]) / step
        row = (uv[:, 1] - grid_v[0]) / step
        np.testing.assert_allclose(col, np.rint(col), atol=1e-4)
        np.testing.assert_allclose(row, np.rint(row), atol=1e-4)
        np.testing.assert_allclose(xyz[b].numpy().mean(axis=0), 0, atol=1e-5)
    # fresh points every epoch, the same points for the same epoch
    assert not np.array_equal(ds.sample(1, 0)["points"], ds.sample(2, 0)["points"])
    np.testing.assert_array_equal(ds.sample(1, 0)["points"], ds.sample(1, 0)["points"])


def test_oversampling_repeats_a_categorys_instances_with_their_own_points(stage2_inputs):
    out, sizes, _ = stage2_inputs
    plain = s2.PointCloudDataset(out, sizes, num_points=40, seed=0, patch_size=P)
    cats = [CATEGORIES[int(plain.arrays[k]["category_id"][j]) - 1].name for k, j in plain.items]
    name = cats[0]
    over = s2.PointCloudDataset(out, sizes, num_points=40, seed=0, patch_size=P, repeats={name: 3})
    assert len(over) == len(plain) + 2 * cats.count(name)
    # Every item of the plain set keeps its index and its points; the copies are of that category.
    assert over.items[: len(plain)] == plain.items
    np.testing.assert_array_equal(over.sample(1, 1)["points"], plain.sample(1, 1)["points"])
    copies = over.items[len(plain):]
    assert {CATEGORIES[int(over.arrays[k]["category_id"][j]) - 1].name for k, j in copies} == {name}
    first = cats.index(name)
    assert copies[0] == plain.items[first] and copies[1] == plain.items[first]
    # A copy is the same instance with other points.
    a, b = over.sample(1, first)["points"], over.sample(1, len(plain))["points"]
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(over.sample(1, first)["R"], over.sample(1, len(plain))["R"])


@pytest.mark.parametrize(("repeats", "match"), [
    ({"beaker": 2}, "unknown categories"),
    ({"tableware": 0}, "integers >= 1"),
    ({"tableware": 1.5}, "integers >= 1"),
    ({"tableware": True}, "integers >= 1"),
    ([("tableware", 2)], "must map"),
])
def test_bad_oversampling_is_refused_naming_it(repeats, match):
    with pytest.raises(InputError, match=f"oversample.*{match}"):
        s2.Stage2Settings(oversample=repeats)


def test_the_recipe_passes_oversampling_from_the_command_line_to_stage_2():
    from export.train.__main__ import _parser
    from export.train.recipe import _stage2_settings

    args = _parser().parse_args(["stage2", "--stage2-oversample", '{"tableware": 3}'])
    config = RecipeConfig.from_dict({**RecipeConfig().to_dict(), "stage2_oversample": args.stage2_oversample})
    assert _stage2_settings(config).oversample == {"tableware": 3}
    assert _stage2_settings(RecipeConfig()).oversample is None


def test_no_handle_categories_means_no_handle_step_work(tmp_path):
    from export.train.__main__ import _parser
    from export.train.loop import StopFlag
    from export.train.recipe import open_run, step_handle

    args = _parser().parse_args(["handle", "--handle-categories", ""])
    assert args.handle_categories == ()
    assert _parser().parse_args(["handle", "--handle-categories", "container"]).handle_categories == ("container",)
    run = open_run(tmp_path / "run", {"handle_categories": ()}, "test")
    assert RecipeConfig.from_dict(json.loads((tmp_path / "run" / "config.json").read_text())).handle_categories == ()
    with StopFlag() as stop:
        assert step_handle(run, Budget(None), stop)
    assert not (tmp_path / "run" / "handle").exists()


def test_oversampling_enters_the_resume_fingerprint_only_when_set():
    assert "oversample" not in s2.Stage2Settings().to_dict()
    assert s2.Stage2Settings(oversample={"tableware": 3}).to_dict()["oversample"] == {"tableware": 3}


def test_stage2_overfits_and_resumes_exactly(stage2_inputs, tmp_path):
    out, sizes, _ = stage2_inputs
    ds = s2.PointCloudDataset(out, sizes, num_points=48, seed=0, patch_size=P)
    small = _Subset(ds, 4)
    settings = s2.Stage2Settings(epochs=40, batch_size=4, lr=3e-3, warmup=0.05, num_points=48, net=TINY_STAGE2,
                                 checkpoint_every=7)
    o = s2.train_stage2(tmp_path / "a", small, settings, Budget(None), {"test": 1}, {"data": "tiny"})
    assert o.finished
    first, last = _first_last(read_log(tmp_path / "a" / "log.jsonl"))
    assert last < 0.6 * first, (first, last)
    s2.train_stage2(tmp_path / "b", small, settings, Budget(None), {"test": 1}, {"data": "tiny"}, max_steps=17)
    s2.train_stage2(tmp_path / "b", small, settings, Budget(None), {"test": 1}, {"data": "tiny"})
    assert [r["loss"] for r in read_log(tmp_path / "a" / "log.jsonl")] == \
        [r["loss"] for r in read_log(tmp_path / "b" / "log.jsonl")]
    # Fine-tuning from a's result starts from its weights: the first loss is a's last level, not a
    # fresh net's; a checkpoint of another net or other features is refused, naming init.
    tuned = replace(settings, epochs=1, init=str(tmp_path / "a" / s2.CHECKPOINT_FILE))
    s2.train_stage2(tmp_path / "c", small, tuned, Budget(None), {"test": 1}, {"data": "tiny"})
    start = read_log(tmp_path / "c" / "log.jsonl")[0]["loss"]
    assert start < 0.6 * first, (first, start)
    for bad in (replace(tuned, net={**TINY_STAGE2, "dim": 16}), replace(tuned, features="no_normals")):
        with pytest.raises(InputError, match="init"):
            s2.build_model(bad)


class _Subset:
    """The first n items of a PointCloudDataset (same sampling)."""

    def __init__(self, ds, n):
        self.ds, self.n, self.mean_sizes = ds, n, ds.mean_sizes

    def __len__(self):
        return self.n

    def batch(self, epoch, items):
        return self.ds.batch(epoch, items)


def test_feature_mask_zeroes_inactive_features_in_the_module():
    torch.manual_seed(0)
    net = PointformerNet(**TINY_STAGE2).eval()
    model = MaskedStage2(net, s2.FEATURE_SETS["no_normals"]).eval()
    pts, xyz, cat = torch.randn(2, 20, 10), torch.randn(2, 20, 3), torch.eye(6)[:2]
    changed = pts.clone()
    changed[:, :, 4:7] = torch.randn(2, 20, 3)  # the normals
    for a, b in zip(model(pts, xyz, cat), model(changed, xyz, cat), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    pts_zero = pts.clone()
    pts_zero[:, :, 4:7] = 0
    for a, b in zip(model(pts, xyz, cat), net(pts_zero, xyz, cat), strict=True):
        torch.testing.assert_close(a, b)
    assert masked_for_export(net, s2.FEATURE_SETS["full"]) is net
    np.testing.assert_array_equal(feature_mask(s2.FEATURE_SETS["depth_only"]),
                                  [0, 0, 0, 1, 0, 0, 0, 1, 1, 1])
    with pytest.raises(InputError, match="features"):
        feature_mask(["depth", "colour"])


# ---------------------------------------------------------------- the recipe


def test_recipe_all_steps_and_variants_on_the_tiny_set(tiny, tmp_path):
    root, _ = tiny
    run = tmp_path / "run"
    common = ["--run-dir", str(run), "--data-root", str(root), "--threads", "1", "--patch-size", str(P),
              "--min-mask-px", "8",
              "--depth-width", "4", "--normals-width", "4", "--stage2-net", json.dumps(TINY_STAGE2),
              "--num-points", "32", "--depth-epochs", "1", "--normals-epochs", "1", "--stage2-epochs", "1",
              "--depth-batch", "4", "--normals-batch", "4", "--stage2-batch", "4", "--stage2-views", "1",
              "--val-objects", "1", "--handle-meshes", "2", "--handle-views", "4", "--handle-epochs", "1",
              "--handle-batch", "8"]
    assert train_main(["stage1", *common]) == 1  # no cache yet: the error names the missing index
    assert train_main(["data", *common]) == 0
    assert train_main(["stage1", "--run-dir", str(run), "--max-steps", "2"]) == EXIT_STOPPED
    # One net alone (two processes can share the work): it finishes, but the freeze waits for the other.
    assert train_main(["stage1", "--run-dir", str(run), "--net", "depth"]) == EXIT_STOPPED
    assert (run / "depth" / s1.NET_FILE).exists() and not (run / "stage1.pt").exists()
    assert train_main(["all", "--run-dir", str(run), "--features", "no_normals"]) == 0
    manifest = json.loads((run / "models_no_normals" / "manifest.json").read_text())
    assert manifest["provenance"]["active_point_features"] == list(s2.FEATURE_SETS["no_normals"])
    assert manifest["patch_size"] == P and manifest["provenance"]["trained"] is True
    # The handle graph is part of the chain: trained once in RUN/handle, added to each model folder.
    assert manifest["handle"]["categories"] == ["tableware", "container"]
    assert manifest["handle"]["provenance"]["data"]["train_meshes"] == 2
    assert set(json.loads((run / "handle" / "validation.json").read_text())) >= {"val_wide/container"}
    # Provenance paths are relative to the run folder, wherever the command ran from.
    assert manifest["provenance"]["command"].endswith("--run-dir . --features no_normals")
    assert "/tmp/" not in (run / "models_no_normals" / "manifest.json").read_text()
    # The validation split: one shape per category, out of stage 1's and stage 2's training and
    # the size prior; the whole Estimator scored on its instances, in their training frames.
    cached = load_windows(run / "cache" / "train")
    held_out = choose_val_objects({w.object_id: w.category for w in cached}, 1)
    assert len(held_out) == len(CATEGORIES)
    val = json.loads((run / "val_no_normals" / "metrics.json").read_text())
    assert val["objects"] == sorted(held_out)
    assert val["score"] == pytest.approx(np.mean([v for v in val["mean"].values() if v == v]))
    val_frames = [json.loads(x) for x in (run / "val_no_normals" / "predictions.jsonl").read_text().splitlines()]
    assert sorted(r["frame"] for r in val_frames) == sorted({w.key for w in cached if w.object_id in held_out})
    assert {o["object_id"] for r in val_frames for o in r["objects"]} <= held_out
    s2_provenance = manifest["provenance"]["training"]["stage2"]["validation"]
    assert s2_provenance["objects"] == sorted(held_out) and s2_provenance["step"] == s2_provenance["selected_step"]
    train_ids = sorted(set(json.loads((run / "cache" / "train" / "index.json").read_text())["object_ids"]) - held_out)
    expected = category_mean_sizes(root, object_ids=train_ids)
    for c in manifest["categories"]:
        np.testing.assert_allclose(c["mean_size"], expected[c["name"]])
    test_frames = [r.key for r in ClearPoseDataset(root / "test").refs()]
    lines = [json.loads(x) for x in (run / "eval_no_normals" / "predictions.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines] == test_frames
    metrics = json.loads((run / "eval_no_normals" / "metrics.json").read_text())
    assert set(metrics["mean"]) >= {"3D25", "5deg5cm"}
    assert not (run / "report").exists()  # a variant's run leaves the report to the full one
    # A stage 2 trained on ground-truth depth and normals (the paper's Table 6): its own folders.
    assert train_main(["all", "--run-dir", str(run), "--features", "full", "--stage2-inputs", "ground_truth"]) == 0
    gt_manifest = json.loads((run / "models_gt" / "manifest.json").read_text())
    assert gt_manifest["provenance"]["stage2_inputs"] == "ground_truth"
    # The handle net was trained once, for both folders: one epoch of 16 views in batches of 8.
    assert gt_manifest["handle"]["provenance"]["train"] == manifest["handle"]["provenance"]["train"]
    assert [r["step"] for r in read_log(run / "handle" / "train" / "log.jsonl")] == [1, 2]
    assert (run / "eval_gt" / "metrics.json").exists() and not (run / "report").exists()
    # The 3D-GCN embedding (the GPV-Pose-style baseline on depth alone, and Table 2's row): its own
    # folders; a stopped stage 2 resumes from the stored settings.
    gcn = ["--embedding", "gcn", "--stage2-net", json.dumps(GCN_NARROW), "--stage2-inputs", "estimated"]
    assert train_main(["stage2", "--run-dir", str(run), "--features", "depth_only", *gcn, "--max-steps", "2"]) == \
        EXIT_STOPPED
    assert (run / "stage2_gcn_depth_only" / "state.pt").exists() and not (run / "stage2").exists()
    assert train_main(["all", "--run-dir", str(run)]) == 0
    log = read_log(run / "stage2_gcn_depth_only" / "log.jsonl")
    assert [r["step"] for r in log] == list(range(1, len(log) + 1)) and len(log) > 2
    baseline = json.loads((run / "models_gcn_depth_only" / "manifest.json").read_text())["provenance"]
    assert baseline["stage2_embedding"] == "gcn" and baseline["training"]["stage2"]["embedding"] == "gcn"
    assert baseline["active_point_features"] == list(s2.FEATURE_SETS["depth_only"])
    assert (run / "eval_gcn_depth_only" / "metrics.json").exists()
    assert train_main(["all", "--run-dir", str(run), "--features", "no_normals"]) == 0
    assert not (run / "models").exists() and not (run / "report").exists()
    assert train_main(["all", "--run-dir", str(run), "--features", "full", "--embedding", "pointformer",
                       "--stage2-net", json.dumps(TINY_STAGE2)]) == 0
    report = json.loads((run / "report" / "report.json").read_text())
    assert set(report["poses"]) == {"full:EST/EST", "full:GT/GT", "full:GT/EST", "full:EST/GT", "no_normals:EST/EST",
                                    "full-gt:GT/GT", "gcn-depth_only:EST/EST", "gcn-no_normals:EST/EST"}
    assert report["models"]["gcn-no_normals"] == "models_gcn_no_normals"
    # The report's TransNet row and the eval step agree: two paths over the same frames.
    full_eval = json.loads((run / "eval" / "metrics.json").read_text())
    assert report["poses"]["full:EST/EST"]["mean"] == pytest.approx(full_eval["mean"], nan_ok=True)
    assert report["poses"]["no_normals:EST/EST"]["mean"] == pytest.approx(metrics["mean"], nan_ok=True)
    pixels = report["pixels"]
    assert pixels["depth_raw"]["n_pixels"] == pixels["depth_completed"]["n_pixels"] > 0
    tables = (run / "report" / "tables.md").read_text()
    assert "Table 3" in tables and "Table 6" in tables
    table1, table2 = (tables.split(f"Table {i}:")[1].split(f"Table {i + 1}:")[0] for i in (1, 2))
    assert "GPV-Pose-style baseline (3D-GCN, depth only)" in table1 and "Pointformer" not in table1
    assert "3D-GCN, estimated depth" in table2 and "Pointformer, estimated depth" in table2
    assert "ground-truth depth" not in table2  # no stage 2 without normals trained on ground truth
    assert "Per axis: TransNet EST/EST" in tables and "Per axis: TransNet GT/GT" in tables
    assert "GT/GT, trained on GT" in tables and "Per axis: TransNet GT/GT, stage 2 trained on GT" in tables
    axes = report["axes"]["full:EST/EST"]
    assert 0 < axes["mean"]["n"] == sum(d["n"] for d in axes["per_category"].values())
    assert sorted(p.name for p in (run / "report" / "plots").iterdir()) == sorted(c[3] for c in CURVES)
    frames = (run / "report" / "frames.jsonl").read_text()
    assert train_main(["report", "--run-dir", str(run)]) == 0  # resumes: nothing to redo
    assert (run / "report" / "frames.jsonl").read_text() == frames
    # An int8 stage 1 added to the models since: the frames are redone with its rows.
    assert quantize_main(["--models", str(run / "models"), "--calibration", str(root), "--patches", "4"]) == 0
    assert train_main(["report", "--run-dir", str(run)]) == 0
    report = json.loads((run / "report" / "report.json").read_text())
    assert "full-int8:EST/EST" in report["poses"] and report["pixels"]["depth_completed_int8"]["n_pixels"] > 0
    assert "int8 stage 1 against fp32" in (run / "report" / "tables.md").read_text()
    depth_log = read_log(run / "depth" / "log.jsonl")
    assert [r["step"] for r in depth_log] == list(range(1, len(depth_log) + 1))


def test_resume_records_drop_a_cut_line_and_what_is_not_kept(tmp_path):
    path = tmp_path / "frames.jsonl"
    lines = [json.dumps({"frame": f"s/{i}", "v": i}) for i in range(4)]
    path.write_text("\n".join(lines[:3]) + "\n" + lines[3][:7])  # a kill cut the last line
    done = resume_records(path, keep=lambda r: r["v"] != 1)
    assert list(done) == ["s/0", "s/2"]
    assert [json.loads(x)["frame"] for x in path.read_text().splitlines()] == ["s/0", "s/2"]
    assert resume_records(tmp_path / "none.jsonl") == {}
