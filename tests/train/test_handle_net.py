"""The handle net's data, training and export (export/silhouette.py, export/nets/silhouette.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")

from modelfolders import copy_models  # noqa: E402

from export import silhouette as S  # noqa: E402
from export.nets.silhouette import SilhouetteNet  # noqa: E402
from export.synth import shapes  # noqa: E402
from export.synth.scene import look_at  # noqa: E402
from transnet_infer import Estimator  # noqa: E402
from transnet_infer.errors import InputError  # noqa: E402
from transnet_infer.models import ModelSet, load_manifest  # noqa: E402

K = np.array([[250.0, 0.0, 80.0], [0.0, 250.0, 60.0], [0.0, 0.0, 1.0]])


def _inside_any_triangle(uv_tri: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel centres inside any projected triangle: a float64 barycentric test at every pixel."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    p = np.stack([u, v], -1).reshape(-1, 2)
    a, e1, e2 = uv_tri[:, 0], uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.abs(det) > 1e-12
    a, e1, e2, det = a[keep], e1[keep], e2[keep], det[keep]
    inside = np.zeros(len(p), bool)
    for s in range(0, len(a), 128):
        d = p[:, None] - a[None, s : s + 128]
        w1 = (d[..., 0] * e2[None, s : s + 128, 1] - d[..., 1] * e2[None, s : s + 128, 0]) / det[s : s + 128]
        w2 = (e1[None, s : s + 128, 0] * d[..., 1] - e1[None, s : s + 128, 1] * d[..., 0]) / det[s : s + 128]
        inside |= ((w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)).any(axis=1)
    return inside.reshape(height, width)


def test_rasterize_matches_a_per_pixel_triangle_test():
    mesh = shapes.tableware(np.random.default_rng(4))
    view = look_at(np.array([0.25, -0.3, 0.2]), np.zeros(3), 0.1)
    window, (u0, v0) = S.rasterize(mesh, view.R_wc, view.C, K, 160, 120)
    p = (mesh.vertices - view.C) @ view.R_wc
    uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    ref = _inside_any_triangle(uv[mesh.faces], 160, 120)
    full = np.zeros_like(ref)
    full[v0 : v0 + window.shape[0], u0 : u0 + window.shape[1]] = window
    # Rasterisation rules differ on the outline only: a pixel-wide band at most.
    differ = full != ref
    assert differ.sum() < 0.08 * ref.sum()
    import cv2

    edge = cv2.morphologyEx(ref.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    assert not (differ & ~edge).any()


def test_rasterize_refuses_a_mesh_behind_the_camera():
    mesh = shapes.tableware(np.random.default_rng(0))
    view = look_at(np.array([0.0, -0.5, 0.0]), np.array([0.0, -1.0, 0.0]), 0.0)
    assert S.rasterize(mesh, view.R_wc, view.C, K, 320, 240) is None


def _box(low, high) -> shapes.Mesh:
    """A closed box mesh, faces wound outward."""
    x0, y0, z0 = low
    x1, y1, z1 = high
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return shapes.Mesh(v, f)


def _mass_offset(mask: np.ndarray) -> np.ndarray:
    """(x, y) of the view's centre of mass from its centre, in pixels."""
    m = mask.astype(np.float64)
    yy, xx = np.mgrid[0 : m.shape[0], 0 : m.shape[1]] + 0.5
    return np.array([(m * xx).sum(), (m * yy).sum()]) / m.sum() - np.array(m.shape[::-1]) / 2


def test_the_labels_point_where_the_silhouette_shows_the_handle():
    # A squat block with a long thin bar along +x: the view is centred on the outline's extent,
    # which the bar stretches its way, so the block's mass sits on the other side of the centre.
    mesh = shapes.merge([_box((-0.03, -0.03, -0.015), (0.03, 0.03, 0.015)),
                         _box((0.03, -0.003, -0.003), (0.15, 0.003, 0.003))])
    s = S.ViewSettings(occlude_p=0.0, morph_p=0.0, elevation=(55.0, 80.0), off_centre=0.1)
    rng = np.random.default_rng(0)
    got = [v for v in (S.sample_view(rng, mesh, s) for _ in range(160)) if v is not None]
    off = np.array([_mass_offset(g[0]) for g in got])
    phi = np.array([g[2] for g in got])
    side = np.abs(np.sin(phi)) > 0.8
    assert side.sum() >= 20
    assert (np.sign(np.sin(phi[side])) == -np.sign(off[side, 0])).mean() > 0.95
    # Seen from above, a bar pointing away from the camera is up in the view (image y grows down).
    ahead = np.abs(np.cos(phi)) > 0.8
    assert ahead.sum() >= 20
    assert (np.sign(np.cos(phi[ahead])) == np.sign(off[ahead, 1])).mean() > 0.95


def _principal_angle(mask: np.ndarray) -> float:
    """Direction (radians, mod pi) of the largest second moment of a view, image x right, y down."""
    m = mask.astype(np.float64)
    yy, xx = np.mgrid[0 : m.shape[0], 0 : m.shape[1]] + 0.5
    w = m / m.sum()
    cx, cy = (w * xx).sum(), (w * yy).sum()
    sxx, syy, sxy = (w * (xx - cx) ** 2).sum(), (w * (yy - cy) ** 2).sum(), (w * (xx - cx) * (yy - cy)).sum()
    return 0.5 * math.atan2(2 * sxy, sxx - syy)


def test_the_container_labels_lie_along_the_long_side_the_silhouette_shows():
    # A flat slab, long along x, seen from high above: the outline's long axis is x's direction
    # in the view, (sin phi, -cos phi) in image coordinates (the tableware test above fixes the
    # convention), up to its sign.
    mesh = _box((-0.08, -0.02, -0.004), (0.08, 0.02, 0.004))
    s = S.ViewSettings(occlude_p=0.0, morph_p=0.0, elevation=(75.0, 85.0), off_centre=0.1)
    rng = np.random.default_rng(1)
    got = [v for v in (S.sample_view(rng, mesh, s) for _ in range(80)) if v is not None]
    assert len(got) >= 40
    err = [S.angle_error(_principal_angle(g[0]), math.atan2(-math.cos(g[2]), math.sin(g[2])), period=2)
           for g in got]
    assert np.median(err) < 4.0 and np.percentile(err, 90) < 10.0


def test_the_wide_containers_keep_x_their_long_side():
    for i in range(30):
        v = S._mesh(0, "train", "container", i).vertices
        assert np.ptp(v[:, 0]) >= np.ptp(v[:, 1])
        np.testing.assert_allclose((v.max(axis=0) + v.min(axis=0)) / 2, 0.0, atol=1e-9)


def test_the_views_are_a_pure_function_of_the_seed():
    s = S.ViewSettings()
    a, b = S.make_set(1, "train", 2, 3, s), S.make_set(1, "train", 2, 3, s, workers=2)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["category"].tolist() == [0] * 6 + [1] * 6 and a["mesh"].tolist() == [0, 0, 0, 1, 1, 1] * 2
    c = S.make_set(2, "train", 2, 3, s)
    assert not np.array_equal(a["mask"], c["mask"])
    with pytest.raises(InputError, match="categories"):
        S.make_set(1, "train", 2, 3, s, categories=("bowl",))


def test_soft_labels_against_a_float64_reference():
    phi = np.array([0.0, 0.01, math.pi, -0.05, 6.2])
    got = S.soft_labels(phi, 36, 5.0).numpy()
    centres = 2 * np.pi * np.arange(36) / 36
    for row, p in zip(got, phi, strict=True):
        d = np.angle(np.exp(1j * (p - centres)))
        ref = np.exp(-0.5 * (d / np.radians(5.0)) ** 2)
        np.testing.assert_allclose(row, ref / ref.sum(), atol=1e-5)
        assert row.sum() == pytest.approx(1.0, abs=1e-6)
    # -0.05 rad wraps to the bins just below 2 pi: the first and last bins share its mass.
    assert got[3, 0] > got[3, 1] and got[3, 35] > got[3, 34]


def test_two_fold_soft_labels_put_half_the_mass_opposite():
    phi = np.array([0.3, 2.0, -1.0])
    fold = np.array([True, False, True])
    got = S.soft_labels(phi, 72, 5.0, fold).numpy()
    centres = 2 * np.pi * np.arange(72) / 72
    for row, p, f in zip(got, phi, fold, strict=True):
        ref = np.zeros(72)
        for at, share in ([(p, 0.5), (p + np.pi, 0.5)] if f else [(p, 1.0)]):
            g = np.exp(-0.5 * (np.angle(np.exp(1j * (at - centres))) / np.radians(5.0)) ** 2)
            ref += share * g / g.sum()
        np.testing.assert_allclose(row, ref, atol=1e-5)


def test_handle_side_offset_against_the_parts_extents():
    # A body of revolution spans [-r, r] about its axis; the box reaches further only on the
    # handle's side, so its centre is half the handle's overhang from the axis.
    ref = []
    for i in range(5):
        body, grip = shapes.tableware_parts(np.random.default_rng([0, 4, i]))
        r = np.abs(body.vertices[:, 0]).max()
        assert body.vertices[:, 0].min() == pytest.approx(-r, abs=1e-9)
        ref.append(max(grip.vertices[:, 0].max() - r, 0.0) / 2)
    assert S.handle_side_offset(meshes=5) == pytest.approx(np.mean(ref), abs=1e-12)
    assert 0.005 < S.handle_side_offset(meshes=5) < 0.03


def test_the_net_checks_its_arguments():
    with pytest.raises(InputError, match="size"):
        SilhouetteNet(size=40)
    with pytest.raises(InputError, match="bins"):
        SilhouetteNet(bins=2)


def test_run_trains_exports_and_the_runtime_uses_it(tmp_path, capsys):
    run, models = tmp_path / "run", copy_models(tmp_path / "models")
    args = ["run", "--run-dir", str(run), "--models", str(models), "--train-meshes", "4", "--train-views", "8",
            "--val-meshes", "2", "--val-views", "4", "--epochs", "2", "--batch-size", "8"]
    assert S.main(args) == 0
    printed = capsys.readouterr().out
    table = json.loads(printed[printed.index("{") : printed.rindex("}") + 1])
    assert set(table) == {f"{s}/{c}" for s in ("val_wide", "val_rendered") for c in S.CATEGORIES}
    assert table["val_wide/container"]["0"]["kept"] == 100.0
    m = load_manifest(models)
    assert m.handle.categories == ("tableware", "container") and m.handle.size == S.ViewSettings().size
    assert m.handle.periods == (1, 2)
    assert m.raw["handle"]["provenance"]["data"]["train_meshes"] == 4
    assert m.handle.centre_shift == (round(S.handle_side_offset(), 6), 0.0)
    # Provenance ships with the models: no path of this machine in it.
    assert str(tmp_path) not in json.dumps(m.raw["handle"])
    # The exported graph computes what the trained net computes.
    net, _ = S.load_net(run)
    data = S._sets(run / S.DATA_FILE)["val_wide"]
    items = np.array([0, 1, len(data["azimuth"]) - 2, len(data["azimuth"]) - 1])  # both categories
    mask, numbers, _ = S._batch(data, items, np.zeros(4, bool), 2)
    assert numbers.shape == (4, 4) and numbers[:, 2:].tolist() == [[1, 0], [1, 0], [0, 1], [0, 1]]
    with torch.no_grad():
        ref = net(mask, numbers).numpy()
    got = ModelSet(models).run("handle", {"mask": mask.numpy(), "view": numbers.numpy()}, 16)["azimuth_logits"]
    np.testing.assert_allclose(got, ref, atol=1e-4)
    # Rerunning finds every step done; other data settings are refused, not mixed in.
    assert S.main(args) == 0
    assert S.main(["data", "--run-dir", str(run), "--train-meshes", "5"]) == 2
    assert "other settings" in capsys.readouterr().err
    # The Estimator on a frame with a tableware instance runs the graph.
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 0.8, np.float32)
    label = np.zeros((120, 160), np.int32)
    label[40:80, 60:100] = 1
    label[90:110, 20:60] = 2
    calls = []
    est = Estimator(models)
    run_graph = est._models.run

    def record(stage, feeds, chunk):
        calls.append(stage)
        return run_graph(stage, feeds, chunk)

    est._models.run = record
    K_frame = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    r = est.estimate(rgb, depth, K_frame, label, {1: "tableware", 2: "container"})
    assert len(r.instances) == 2 and calls == ["stage1", "stage2", "handle"]
