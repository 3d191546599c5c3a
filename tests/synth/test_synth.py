"""Tests of the synthetic data generator (export/synth): geometry, conventions, sensor, layout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("mitsuba", reason="needs the 'synth' extra: pip install '.[synth]'")

from export.synth import generate as gen  # noqa: E402
from export.synth import render, scene, sensor, shapes  # noqa: E402

# The independent dataset checker lives in shared/ beside the clone (as CI lays it out), not in the repository.
CHECKER = Path(__file__).resolve().parents[2].parent / "shared" / "tools" / "check_clearpose.py"
W, H, SPP = 96, 72, 4
CFG = gen.SynthConfig(seed=3, width=W, height=H, K=tuple(gen.scaled_intrinsics(W, H).ravel()), spp=SPP,
                      frames=2, train_instances=2, test_instances=1)


# ---------------------------------------------------------------- independent references


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Minimal OBJ parser (v and triangular f lines), written apart from the writer."""
    v, f = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts and parts[0] == "f":
            f.append([int(x.split("/")[0]) - 1 for x in parts[1:4]])
    return np.array(v), np.array(f)


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distances (P, T) from points to triangles: the minimum over the projection onto the
    plane (when inside) and the three edge segments, all brute force in float64."""
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
    d_plane = np.einsum("ptk,tk->pt", p[:, None] - a[None], n)
    q = p[:, None] - d_plane[..., None] * n[None]
    inside = np.ones(d_plane.shape, bool)
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ptk,tk->pt", np.cross(y - x, q - x[None]), n) >= 0
    best = np.where(inside, np.abs(d_plane), np.inf)
    for x, y in ((a, b), (b, c), (c, a)):
        e = y - x
        s = np.clip(np.einsum("ptk,tk->pt", p[:, None] - x[None], e) / np.einsum("tk,tk->t", e, e), 0, 1)
        best = np.minimum(best, np.linalg.norm(p[:, None] - (x[None] + s[..., None] * e[None]), axis=-1))
    return best


def covered_pixel_centres(tri_uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """Pixels whose centre (integer u, v) lies in at least one projected triangle (T, 3, 2):
    exact barycentric tests, no rasteriser conventions involved."""
    out = np.zeros((height, width), bool)
    lo = np.clip(np.floor(tri_uv.reshape(-1, 2).min(0)).astype(int), 0, [width - 1, height - 1])
    hi = np.clip(np.ceil(tri_uv.reshape(-1, 2).max(0)).astype(int), 0, [width - 1, height - 1])
    v, u = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    q = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]

    def cross(o, x, y):
        return (x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1]) - (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0])

    hit = np.zeros(len(q), bool)
    for k in range(0, len(a), 2048):
        sa, sb, sc = a[None, k:k + 2048], b[None, k:k + 2048], c[None, k:k + 2048]
        d1, d2, d3 = cross(sa, sb, q[:, None]), cross(sb, sc, q[:, None]), cross(sc, sa, q[:, None])
        inside = ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
        hit |= inside.any(1)
    out[v.ravel()[hit], u.ravel()[hit]] = True
    return out


def polygon_area(n: int, r: float) -> float:
    return 0.5 * n * r * r * np.sin(2 * np.pi / n)


# ---------------------------------------------------------------- shapes


@settings(max_examples=20, deadline=None)
@given(st.floats(0.02, 0.1), st.floats(0.1, 0.9), st.floats(0.02, 0.3), st.floats(0.05, 0.5))
def test_revolve_volume_matches_polygonal_shell(R, inner_frac, h, floor_frac):
    r, f = R * inner_frac, h * floor_frac
    profile = np.array([[0, 0], [R, 0], [R, h], [r, h], [r, f], [0, f]], float)
    mesh = shapes.revolve(profile)
    n = shapes.SEGMENTS
    expected = polygon_area(n, R) * h - polygon_area(n, r) * (h - f)
    assert shapes.is_watertight(mesh)
    assert shapes.signed_volume(mesh) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("category", sorted(shapes.GENERATORS))
@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_category_meshes_are_closed_box_centred_solids(category, seed):
    mesh = shapes.GENERATORS[category](np.random.default_rng(seed))
    assert shapes.is_watertight(mesh)
    assert shapes.signed_volume(mesh) > 0
    centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
    np.testing.assert_allclose(centre, 0, atol=1e-12)
    assert 0.01 < mesh.extents.min() and mesh.extents.max() < 0.35
    if category == "container":  # two_fold: mirror images about the xz and yz planes are the mesh
        v = np.round(mesh.vertices, 9)
        keys = {tuple(p) for p in v}
        for flip in ((1, -1, 1), (-1, 1, 1)):
            assert {tuple(p) for p in np.round(v * flip, 9)} == keys
        assert mesh.extents[0] >= mesh.extents[1]
    if category == "tableware":  # the handle sticks out along +x
        assert mesh.vertices[:, 0].max() > -mesh.vertices[:, 0].min() - 1e-9
        assert mesh.extents[0] > mesh.extents[1] + 0.01


def test_watertight_check_catches_a_hole():
    mesh = shapes.water_cup(np.random.default_rng(0))
    assert not shapes.is_watertight(shapes.Mesh(mesh.vertices, mesh.faces[1:]))


# ---------------------------------------------------------------- camera conventions


def test_mitsuba_sensor_rays_are_spec_pixel_centre_rays():
    """Mitsuba's ray through film point ((u + 0.5) / W, (v + 0.5) / H) is K^-1 [u, v, 1]."""
    mi = render.mitsuba()
    K = np.array([[80.0, 0, 41.3], [0, 80.0, 30.2], [0, 0, 1]])
    view = scene.look_at(np.array([0.3, -0.5, 0.4]), np.zeros(3), 0.2)
    s = render.mitsuba_sensor(K, W, H, view, 1, 0)
    for u, v in [(0, 0), (95, 71), (41, 30), (10, 60)]:
        ray, _ = s.sample_ray(0.0, 0.5, mi.ScalarPoint2f((u + 0.5) / W, (v + 0.5) / H), mi.ScalarPoint2f(0.5, 0.5))
        d_cam = np.linalg.solve(K, [u, v, 1.0])
        expected = view.R_wc @ (d_cam / np.linalg.norm(d_cam))
        np.testing.assert_allclose(np.array(ray.d), expected, atol=1e-5)


def test_scaled_intrinsics_scale_about_the_image_corner():
    K = gen.scaled_intrinsics(320, 240)
    P = np.array([0.05, -0.03, 0.7])
    uv640 = (gen.scaled_intrinsics(640, 480) @ P)[:2] / P[2]
    np.testing.assert_allclose((K @ P)[:2] / P[2], (uv640 + 0.5) / 2 - 0.5)


def test_mitsuba_sensor_refuses_unequal_focal_lengths():
    K = np.array([[80.0, 0, 48], [0, 90.0, 36], [0, 0, 1]])
    with pytest.raises(ValueError, match="fx == fy"):
        render.mitsuba_sensor(K, W, H, scene.look_at(np.array([0, -1.0, 1]), np.zeros(3), 0), 1, 0)


# ---------------------------------------------------------------- a tiny generated dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "a"
    stats = gen.generate_dataset(root, CFG, {"train": 1, "test": 1}, workers=1, progress=False)
    assert stats["frames"] == 4
    return root


def frames_of(root: Path):
    from scipy.io import loadmat

    for meta_path in sorted(root.glob("*/*/metadata.mat")):
        meta = loadmat(meta_path)
        for key in sorted(k for k in meta if k.isdigit()):
            yield meta_path.parent, key, meta[key][0, 0]


def load_png(scene_dir: Path, key: str, suffix: str) -> np.ndarray:
    return cv2.imread(str(scene_dir / f"{key}-{suffix}.png"), cv2.IMREAD_UNCHANGED)


def test_depth_and_normals_lie_on_the_posed_meshes(tiny):
    names = dict(line.split(",") for line in (tiny / "objects.csv").read_text().split())
    v_grid, u_grid = np.mgrid[:H, :W]
    checked = 0
    for scene_dir, key, rec in frames_of(tiny):
        K = rec["intrinsic_matrix"]
        depth = load_png(scene_dir, key, "depth_true") / float(rec["factor_depth"].ravel()[0])
        nrm = load_png(scene_dir, key, "normal_true")[..., ::-1] / 255.0 * 2 - 1
        label = load_png(scene_dir, key, "label")
        for j, oid in enumerate(rec["cls_indexes"].ravel()):
            m = (label == oid) & (depth > 0)
            if m.sum() < 10:
                continue
            v, f = read_obj(tiny / "model" / names[str(oid)] / f"{names[str(oid)]}.obj")
            Rm, t = rec["poses"][:, :3, j], rec["poses"][:, 3, j]
            Vc = v @ Rm.T + t
            a, b, c = Vc[f[:, 0]], Vc[f[:, 1]], Vc[f[:, 2]]
            idx = np.flatnonzero(m.ravel())[:: max(1, m.sum() // 60)]
            d = depth.ravel()[idx]
            uv1 = np.stack([u_grid.ravel()[idx], v_grid.ravel()[idx], np.ones(len(idx))])
            P = np.linalg.solve(K, uv1).T * d[:, None]
            dist = point_triangle_distance(P, a, b, c)
            assert np.median(dist.min(1)) < 0.002, f"object {oid}: {np.median(dist.min(1)) * 1000:.2f} mm"
            face_n = np.cross(b - a, c - a)[dist.argmin(1)]
            face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
            face_n *= -np.sign(np.einsum("ij,ij->i", face_n, P))[:, None]
            gt_n = nrm.reshape(-1, 3)[idx]
            cos = np.einsum("ij,ij->i", face_n, gt_n / np.linalg.norm(gt_n, axis=1, keepdims=True))
            assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 8.0
            checked += 1
    assert checked >= 3


def test_labels_match_rasterised_mesh_projections(tiny):
    names = dict(line.split(",") for line in (tiny / "objects.csv").read_text().split())
    n_iou = 0
    for scene_dir, key, rec in frames_of(tiny):
        K, label = rec["intrinsic_matrix"], load_png(scene_dir, key, "label")
        rasters = {}
        for j, oid in enumerate(rec["cls_indexes"].ravel()):
            v, f = read_obj(tiny / "model" / names[str(oid)] / f"{names[str(oid)]}.obj")
            P = v @ rec["poses"][:, :3, j].T + rec["poses"][:, 3, j]
            uv = (P @ K.T)[:, :2] / P[:, 2:]
            rasters[oid] = covered_pixel_centres(uv[f], H, W)
        for oid, r in rasters.items():
            seen = label == oid
            assert seen[~r].sum() == 0, f"label {oid} outside its projection"
            others = np.zeros_like(r)
            for o2, r2 in rasters.items():
                others |= r2 if o2 != oid else False
            if not (r & others).any() and not ((label > max(rasters)) & r).any() and r.sum() > 30:
                iou = (seen & r).sum() / (seen | r).sum()
                assert iou > 0.97, f"object {oid}: IoU {iou:.2f}"
                n_iou += 1
    assert n_iou >= 1


def test_metadata_fields_and_box_centres(tiny):
    for scene_dir, key, rec in frames_of(tiny):
        n = rec["cls_indexes"].size
        assert rec["poses"].shape == (3, 4, n) and rec["center"].shape == (n, 2) and rec["bbox"].shape == (n, 4)
        assert float(rec["factor_depth"].ravel()[0]) == 1000.0
        label = load_png(scene_dir, key, "label")
        for j, oid in enumerate(rec["cls_indexes"].ravel()):
            vs, us = np.nonzero(label == oid)
            np.testing.assert_array_equal(rec["bbox"][j], [us.min(), vs.min(), us.max(), vs.max()])
            uvw = rec["intrinsic_matrix"] @ rec["poses"][:, 3, j]
            np.testing.assert_allclose(rec["center"][j], uvw[:2] / uvw[2])


def test_test_split_uses_held_out_instances(tiny):
    import json

    splits = json.loads((tiny / "splits.json").read_text())
    assert not set(splits["train"]["objects"]) & set(splits["test"]["objects"])
    names = dict(line.split(",") for line in (tiny / "objects.csv").read_text().split())
    for scene_dir, _, rec in frames_of(tiny):
        split = scene_dir.parent.name
        assert {names[str(i)] for i in rec["cls_indexes"].ravel()} <= set(splits[split]["objects"])


def test_raw_depth_differs_on_glass_and_matches_elsewhere(tiny):
    for scene_dir, key, rec in frames_of(tiny):
        raw = load_png(scene_dir, key, "depth") / 1000.0
        true = load_png(scene_dir, key, "depth_true") / 1000.0
        label = load_png(scene_dir, key, "label")
        glass = np.isin(label, rec["cls_indexes"].ravel())
        band = sensor.silhouette_band(glass, label)
        bg = ~glass & ~band & (true > 0) & (raw > 0)
        lo, hi = sensor.RANGES["noise_a"][1], sensor.RANGES["noise_b"][1]
        assert np.all(np.abs(raw[bg] - true[bg]) <= 5 * (lo + hi * true[bg] ** 2) + 0.0006)
        assert np.mean(raw[~glass & ~band & (true > 0)] == 0) <= sensor.RANGES["background_missing"][1] + 0.01
        inner = glass & ~band
        if inner.sum() > 50:
            assert np.mean(np.abs(raw[inner] - true[inner]) > 0.005) > 0.5


def test_sensor_model_proportions_are_the_parameters():
    rng = np.random.default_rng(5)
    true = np.full((120, 160), 0.8, np.float32)
    true[30:90, 40:120] = 0.6
    behind = true.copy()
    behind[30:90, 40:120] = 0.85
    label = np.zeros((120, 160), np.int32)
    label[30:90, 40:120] = 4
    p = sensor.sample_params(rng)
    raw = sensor.simulate(true, behind, label, frozenset({4}), p, rng)
    inner = raw.glass_class >= 0
    n = inner.sum()
    assert abs(np.mean(raw.glass_class[inner] == 0) - p.glass_missing) <= 1 / n
    assert abs(np.mean(raw.glass_class[inner] == 1) - p.glass_surface) <= 1 / n
    assert np.all(raw.depth[raw.glass_class == 0] == 0)
    behind_px = raw.glass_class == 2
    assert np.all(np.abs(raw.depth[behind_px] - 0.85) <= 5 * p.sigma(0.85) + 0.0006)
    surf_px = raw.glass_class == 1
    assert np.all(np.abs(raw.depth[surf_px] - 0.6) <= 5 * p.surface_noise_scale * p.sigma(0.6) + 0.0006)
    assert np.all(np.round(raw.depth * 1000) == raw.depth * 1000)  # millimetre quantisation
    flying = raw.depth[raw.flying]
    assert np.all((flying >= 0.6 - 0.01) & (flying <= 0.85 + 0.01))


def test_determinism_across_workers_and_resume(tiny, tmp_path):
    files = sorted(p.relative_to(tiny) for p in tiny.rglob("*") if p.is_file())
    mtimes = {p: (tiny / p).stat().st_mtime_ns for p in files}
    assert gen.generate_dataset(tiny, CFG, {"train": 1, "test": 1}, workers=1, progress=False)["frames"] == 0
    assert {p: (tiny / p).stat().st_mtime_ns for p in files} == mtimes
    other = tmp_path / "b"
    gen.generate_dataset(other, CFG, {"train": 1, "test": 1}, workers=2, progress=False)
    assert sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file()) == files
    for p in files:
        assert (tiny / p).read_bytes() == (other / p).read_bytes(), p


def test_resume_renders_only_missing_frames(tiny, tmp_path):
    import shutil

    copy = tmp_path / "c"
    shutil.copytree(tiny, copy)
    victim = copy / "train" / "scene_00000" / "000001-color.png"
    victim.unlink()
    assert gen.generate_dataset(copy, CFG, {"train": 1, "test": 1}, workers=1, progress=False)["frames"] == 1
    assert victim.read_bytes() == (tiny / victim.relative_to(copy)).read_bytes()


def test_other_settings_are_refused(tiny):
    from transnet_infer.errors import DatasetError

    with pytest.raises(DatasetError, match="spp"):
        gen.prepare_root(tiny, gen.SynthConfig(**{**CFG.__dict__, "spp": SPP + 1}))


def test_reader_round_trip(tiny):
    from scipy.io import loadmat

    from transnet_infer.io import ClearPoseDataset

    ds = ClearPoseDataset(tiny)
    refs = ds.refs()
    assert len(refs) == 4
    library = {o.object_id: o for o in scene.build_library(CFG.seed, CFG.train_instances, CFG.test_instances)}
    for ref in refs:
        frame = ds.load(ref)
        rec = loadmat(ref.scene_dir / "metadata.mat")[ref.frame_id][0, 0]
        np.testing.assert_allclose(frame.K, rec["intrinsic_matrix"])
        assert frame.rgb.shape == (H, W, 3) and frame.depth_unit == pytest.approx(0.001)
        assert [i.object_id for i in frame.instances] == list(rec["cls_indexes"].ravel())
        assert frame.skipped == ()
        for j, inst in enumerate(frame.instances):
            obj = library[inst.object_id]
            assert (inst.name, inst.category) == (obj.name, obj.category)
            np.testing.assert_allclose(inst.R, rec["poses"][:, :3, j], atol=1e-9)
            np.testing.assert_allclose(inst.t, rec["poses"][:, 3, j], atol=1e-6)
            np.testing.assert_allclose(inst.size, obj.mesh.extents, atol=2e-6)
        raw = load_png(ref.scene_dir, ref.frame_id, "depth")
        np.testing.assert_allclose(frame.depth, raw / 1000.0, atol=1e-7)


@pytest.mark.skipif(not CHECKER.exists(), reason=f"no shared dataset checker at {CHECKER} (<repo>/../shared/tools/)")
def test_shared_checker_accepts_the_tiny_dataset(tiny):
    out = subprocess.run([sys.executable, str(CHECKER), str(tiny)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().splitlines()[-1].startswith("OK"), out.stdout
