"""Tests of the generator's variety, profiles and crop-window rendering (export/synth)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

pytest.importorskip("mitsuba", reason="needs the 'synth' extra: pip install '.[synth]'")

from export.synth import generate as gen  # noqa: E402
from export.synth import render, scene, shapes  # noqa: E402
from export.synth.profiles import PROFILES, TEXTURE_FAMILIES_HELD_OUT, TEXTURE_FAMILIES_TRAIN  # noqa: E402

ACC = PROFILES["accuracy"]
W, H = 64, 48
CFG = gen.SynthConfig(seed=4, width=W, height=H, K=None, spp=4, frames=3, train_instances=1, test_instances=1,
                      background=(2, 2), universe=ACC.universe, profile="accuracy", variety=ACC.variety)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("variety")
    gen.generate_dataset(root, CFG, {"train": 1}, workers=1, progress=False)
    return root


def test_container_section_ratio_stays_clearly_oblong():
    ratios = [np.divide(*shapes.container(np.random.default_rng([9, k])).extents[[1, 0]]) for k in range(40)]
    assert min(ratios) >= shapes.CONTAINER_RATIO[0] - 1e-9 and max(ratios) <= 0.8 + 1e-9
    assert max(ratios) > 0.7 and min(ratios) < 0.6  # the whole range is used


def test_tableware_handle_is_the_plus_x_component():
    for k in range(12):
        mesh = shapes.tableware(np.random.default_rng([5, k]))
        f = mesh.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
        adj = coo_matrix((np.ones(len(edges)), edges.T), shape=(len(mesh.vertices),) * 2)
        n, comp = connected_components(adj, directed=False)
        assert n == 2
        sizes = np.bincount(comp)
        grip, body = mesh.vertices[comp == np.argmin(sizes)], mesh.vertices[comp == np.argmax(sizes)]
        assert grip.mean(0)[0] > body.mean(0)[0] + 0.02
        assert abs(grip.mean(0)[1]) < 1e-3
        assert grip[:, 0].max() == pytest.approx(mesh.vertices[:, 0].max())


def _scene_handles(tmp_path: Path, seed: int = 2):
    library = scene.build_library(seed, 1, 1, ACC.universe)
    paths = {}
    for o in library:
        paths[o.object_id] = tmp_path / f"{o.name}.obj"
        paths[o.object_id].write_text(gen.writer.obj_text(o.mesh))
    spec = scene.sample_scene(scene.scene_rng(seed, "train", 0, universe=ACC.universe), library, "train", 1,
                              ACC.variety)
    return spec, render.load_scene(spec, paths)


def test_crop_window_render_equals_the_same_window_of_a_full_render(tmp_path):
    w, h, spp = 80, 60, 64
    spec, handles = _scene_handles(tmp_path)
    K, view = gen.scaled_intrinsics(w, h), spec.views[0]
    gt = render.trace_ground_truth(handles, K, w, h, view)
    regions = render.object_regions(gt.label, handles.glass_ids, pad=4)
    assert regions, "no object in view"
    x0, y0, x1, y1 = regions[0]
    assert (x1 - x0) * (y1 - y0) < w * h  # a real window, not the frame
    full_a = render.render_hdr(handles, K, w, h, view, spp, seed=1)
    full_b = render.render_hdr(handles, K, w, h, view, spp, seed=2)
    crop = render.render_hdr(handles, K, w, h, view, spp, seed=3, crop=regions[0])
    assert crop.shape == (y1 - y0, x1 - x0, 3)

    a, b = full_a[y0:y1, x0:x1], full_b[y0:y1, x0:x1]
    noise = np.abs(a - b).mean()
    err = np.abs(crop - a).mean()
    # another seed of the same window is as far from the full render as another full render is
    assert err < 1.25 * noise
    assert np.abs(crop.mean((0, 1)) - a.mean((0, 1))).max() < 0.02 * a.mean()
    # and much closer than the window 3 px off (the geometry lines up), compared on smoothed images
    sa, sb = cv2.GaussianBlur(full_a, (0, 0), 1.5), cv2.GaussianBlur(full_b, (0, 0), 1.5)
    dy = 3 if y1 + 3 <= h else -3
    shifted = np.abs(sb[y0 + dy:y1 + dy, x0:x1] - sa[y0:y1, x0:x1]).mean()
    same = np.abs(sb[y0:y1, x0:x1] - sa[y0:y1, x0:x1]).mean()
    assert same < 0.5 * shifted


def test_feather_weight_is_one_inside_and_open_only_away_from_the_frame_edge():
    wgt = render.feather_weight((0, 10, 30, 40), 100, 80, pad=5)
    assert wgt.shape == (30, 30)
    assert wgt[15, :5].min() == 1.0  # x0 = 0 is the frame edge: no ramp
    assert wgt[0, 15] < 0.2 and wgt[-1, 15] < 0.2 and wgt[15, -1] < 0.2
    assert np.all(wgt[5:-5, :-5] == 1.0)


def test_object_regions_hold_every_jittered_network_patch():
    label = np.zeros((240, 320), np.int32)
    label[40:120, 60:76] = 1  # a tall bottle: its patch is a square of 1.2 x 80 px
    label[70:110, 84:120] = 2  # next to it: its window overlaps the bottle's and is merged
    label[180:200, 250:290] = 3
    label[0:10, 0:12] = 4  # at the frame corner: clipped
    regions = render.object_regions(label, frozenset({1, 2, 3, 4}), pad=4)
    assert len(regions) == 3
    for oid in (1, 2, 3, 4):
        vs, us = np.nonzero(label == oid)
        side = 1.32 * max(np.ptp(us) + 1, np.ptp(vs) + 1)  # crop_scale 1.2 with +10 % scale jitter
        cu, cv = (us.min() + us.max() + 1) / 2, (vs.min() + vs.max() + 1) / 2
        need = (max(0, cu - side / 2), max(0, cv - side / 2), min(320, cu + side / 2), min(240, cv + side / 2))
        assert any(x0 <= need[0] and need[2] <= x1 and y0 <= need[1] and need[3] <= y1
                   for x0, y0, x1, y1 in regions), oid
    covered = np.zeros(label.shape, bool)
    for x0, y0, x1, y1 in regions:
        covered[y0:y1, x0:x1] = True
    assert covered.mean() < 0.5


def test_intrinsics_are_drawn_per_frame_within_the_jitter(tiny):
    from scipy.io import loadmat

    v = ACC.variety
    bases = {c.name: c for c in v.cameras}
    sdir = tiny / "train" / "scene_00000"
    cams = json.loads((sdir / "camera.json").read_text())
    meta = loadmat(sdir / "metadata.mat")
    assert sorted(cams) == [f"{f:06d}" for f in range(CFG.frames)]
    Ks = []
    for fid, c in cams.items():
        K = np.array(c["K"])
        base = gen.camera_intrinsics(bases[c["camera"]], W, H)
        assert K[0, 0] == K[1, 1]
        assert abs(K[0, 0] / base[0, 0] - 1) <= v.focal_jitter + 1e-12
        assert np.abs(K[:2, 2] - base[:2, 2]).max() <= v.principal_jitter + 1e-9
        np.testing.assert_allclose(meta[fid][0, 0]["intrinsic_matrix"], K)
        Ks.append(K)
    assert not np.allclose(Ks[0], Ks[1])


def test_camera_intrinsics_of_another_aspect_keep_fx_equal_fy_and_centre_offset():
    cam = PROFILES["novel"].variety.cameras[0]
    K = gen.camera_intrinsics(cam, 424, 300)
    assert K[0, 0] == K[1, 1] == pytest.approx(cam.f / 2)
    assert (K[1, 2] + 0.5) - 150 == pytest.approx((cam.cy + 0.5 - cam.height / 2) / 2)


def test_config_records_the_variety_and_refuses_another(tiny):
    from transnet_infer.errors import DatasetError

    saved = json.loads((tiny / "synth_config.json").read_text())
    assert saved["profile"] == "accuracy" and saved["background"] == [2, 2] and saved["K"] is None
    assert [c["name"] for c in saved["variety"]["cameras"]] == [c.name for c in ACC.variety.cameras]
    other = gen.SynthConfig(**{**CFG.__dict__, "variety": PROFILES["novel"].variety})
    with pytest.raises(DatasetError, match="variety"):
        gen.prepare_root(tiny, other)


def test_resume_rewrites_identical_bytes(tiny, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    sdir = copy / "train" / "scene_00000"
    label = cv2.imread(str(sdir / "000000-label.png"), cv2.IMREAD_UNCHANGED)
    regions = render.object_regions(label, frozenset(int(i) for i in np.unique(label) if 0 < i <= 12))
    covered = np.zeros(label.shape, bool)
    for x0, y0, x1, y1 in regions:
        covered[y0:y1, x0:x1] = True
    assert covered.mean() < 0.75  # frame 0 takes the window path (background + crop windows)
    for p in [*sdir.glob("000000-*.png"), sdir / "metadata.mat", sdir / "camera.json"]:
        p.unlink()
    assert gen.generate_dataset(copy, CFG, {"train": 1}, workers=1, progress=False)["frames"] == 1
    for p in sorted((tiny / "train" / "scene_00000").iterdir()):
        assert (sdir / p.name).read_bytes() == p.read_bytes(), p.name


def test_novel_profile_is_unlike_the_training_profile():
    acc, nov = PROFILES["accuracy"], PROFILES["novel"]
    assert (nov.width, nov.height) != (acc.width, acc.height)
    assert nov.universe != acc.universe
    a, n = acc.variety, nov.variety
    assert not {c.name for c in a.cameras} & {c.name for c in n.cameras}
    fovs = lambda cams, w: {round(float(gen.camera_intrinsics(c, w, 480)[0, 0]), 1) for c in cams}  # noqa: E731
    assert not fovs(a.cameras, acc.width) & fovs(n.cameras, nov.width)
    assert set(a.texture_families) == set(TEXTURE_FAMILIES_TRAIN)
    assert set(n.texture_families) == set(TEXTURE_FAMILIES_HELD_OUT)
    assert not set(a.table_materials) & set(n.table_materials)
    assert (a.sky, a.light_kind) != (n.sky, n.light_kind)
    # shapes come from other streams: no novel mesh equals any mesh of the training profile
    train = scene.build_library(0, 3, 2, acc.universe)
    novel = scene.build_library(0, 1, 3, nov.universe)
    for o in novel:
        assert all(o.mesh.vertices.shape != t.mesh.vertices.shape or not np.allclose(o.mesh.vertices, t.mesh.vertices)
                   for t in train if t.category == o.category)


def test_profiles_validate():
    for p in PROFILES.values():
        p.variety.validate()
        K = None if p.universe else tuple(gen.scaled_intrinsics(p.width, p.height).ravel())
        gen.SynthConfig(width=p.width, height=p.height, K=K, spp=p.spp, background=p.background,
                        universe=p.universe, variety=p.variety).validate()
