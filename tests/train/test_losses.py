"""Losses of export/losses.py against independent float64 NumPy references."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'export' extra: pip install '.[export]'")

import torch  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from export.losses import (  # noqa: E402
    CONFIDENCE_ALPHA,
    STAGE2_WEIGHTS,
    Stage2Prediction,
    Stage2Target,
    depth_loss,
    normal_loss,
    normals_from_depth,
    stage2_loss,
)
from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net  # noqa: E402
from transnet_infer.categories import BY_NAME  # noqa: E402
from transnet_infer.errors import InputError  # noqa: E402

T = torch.float64


def _pix_dirs(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(3, h, w) K^-1 [u, v, 1] of every pixel centre."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.einsum("ij,jhw->ihw", np.linalg.inv(K), np.stack([u, v, np.ones_like(u)]))


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a)


K0 = np.array([[60.0, 0.0, 7.5], [0.0, 55.0, 8.0], [0.0, 0.0, 1.0]])


# ---- depth and normal losses ---------------------------------------------------------------


def _ref_smooth(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, dirs: np.ndarray) -> float:
    """Loop over pixels: normals by forward differences of back-projected points, 1 - cos."""
    h, w = pred.shape
    costs = []
    for i in range(h - 1):
        for j in range(w - 1):
            if not (mask[i, j] and mask[i + 1, j] and mask[i, j + 1]):
                continue
            normals = []
            for d in (pred, gt):
                p = d[..., None] * dirs.transpose(1, 2, 0)
                normals.append(_unit(np.cross(p[i + 1, j] - p[i, j], p[i, j + 1] - p[i, j])))
            costs.append(1.0 - normals[0] @ normals[1])
    return float(np.mean(costs))


def test_depth_loss_terms_match_reference():
    rng = np.random.default_rng(1)
    h = w = 9
    gt = 0.6 + 0.1 * rng.random((h, w))
    pred = gt + 0.02 * rng.standard_normal((h, w))
    mask = rng.random((h, w)) > 0.2
    dirs = _pix_dirs(K0, h, w)
    total, terms = depth_loss(
        torch.tensor(pred, dtype=T)[None, None], torch.tensor(gt, dtype=T)[None, None],
        torch.tensor(mask)[None, None], torch.tensor(dirs, dtype=T)[None],
    )
    mse = np.mean((pred - gt)[mask] ** 2)
    smooth = _ref_smooth(pred, gt, mask, dirs)
    assert terms["mse"].item() == pytest.approx(mse, rel=1e-9)
    assert terms["smooth"].item() == pytest.approx(smooth, rel=1e-9)
    assert total.item() == pytest.approx(mse + 0.001 * smooth, rel=1e-9)


def test_depth_loss_averages_over_the_batch_mask_with_true_depth():
    rng = np.random.default_rng(2)
    gt = 0.5 + rng.random((2, 1, 6, 6))
    pred = gt + rng.standard_normal((2, 1, 6, 6))
    mask = np.zeros((2, 1, 6, 6), dtype=bool)
    mask[0, 0, :2] = True  # 12 pixels in patch 0, 1 in patch 1: a per-patch mean would differ
    mask[1, 0, 3, 3] = True
    dirs = np.broadcast_to(_pix_dirs(K0, 6, 6), (2, 3, 6, 6)).copy()
    want = np.mean((pred - gt)[mask] ** 2)
    mask[1, 0, 3, 4], gt[1, 0, 3, 4] = True, 0.0  # no true depth: must not count although masked
    _, terms = depth_loss(*(torch.tensor(a) for a in (pred, gt, mask, dirs)))
    assert terms["mse"].item() == pytest.approx(want, rel=1e-9)


def test_depth_relief_term_is_the_error_about_each_instances_own_mean():
    rng = np.random.default_rng(3)
    gt = 0.5 + rng.random((3, 1, 7, 7))
    pred = gt + 0.05 * rng.standard_normal((3, 1, 7, 7))
    mask = rng.random((3, 1, 7, 7)) > np.array([0.2, 0.7, 0.9])[:, None, None, None]  # unequal sizes
    gt[0, 0, 0, 0], mask[0, 0, 0, 0] = 0.0, True  # no true depth: out of both the mean and the term
    dirs = np.broadcast_to(_pix_dirs(K0, 7, 7), (3, 3, 7, 7)).copy()
    valid = mask & (gt > 0)
    centred = np.concatenate([e - e.mean() for e in ((pred - gt)[b][valid[b]] for b in range(3))])
    total, terms = depth_loss(*(torch.tensor(a) for a in (pred, gt, mask, dirs)), relief_weight=2.5)
    assert terms["relief"].item() == pytest.approx(np.mean(centred ** 2), rel=1e-9)
    assert total.item() == pytest.approx(terms["mse"].item() + 0.001 * terms["smooth"].item()
                                         + 2.5 * np.mean(centred ** 2), rel=1e-9)
    # An instance off by a constant distance has the right relief: only the MSE sees it.
    shifted = gt + np.array([0.03, -0.02, 0.1])[:, None, None, None]
    _, terms = depth_loss(*(torch.tensor(a) for a in (shifted, gt, mask, dirs)), relief_weight=1.0)
    assert terms["relief"].item() == pytest.approx(0.0, abs=1e-15) and terms["mse"].item() > 1e-4


def test_empty_mask_gives_zero_not_nan():
    z = torch.zeros(1, 1, 5, 5, dtype=T, requires_grad=True)
    total, terms = depth_loss(z, z.detach() + 1, torch.zeros(1, 1, 5, 5, dtype=torch.bool),
                              torch.tensor(_pix_dirs(K0, 5, 5))[None], relief_weight=1.0)
    total.backward()
    assert total.item() == 0.0 and terms["smooth"].item() == 0.0 and terms["relief"].item() == 0.0
    assert torch.isfinite(z.grad).all()


@settings(max_examples=30, deadline=None)
@given(
    tilt=st.floats(0.0, 1.0), azimuth=st.floats(0.0, 2 * np.pi), dist=st.floats(0.3, 2.0),
    fx=st.floats(200.0, 900.0), fy=st.floats(200.0, 900.0),
    cx=st.floats(-50.0, 50.0), cy=st.floats(-50.0, 50.0),
)
def test_smoothness_normals_of_a_plane_are_its_normal(tilt, azimuth, dist, fx, fy, cx, cy):
    # Plane n . P = -dist with n facing the camera (n_z < 0); tilt below ~57 degrees.
    n = _unit(np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)]))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dirs = _pix_dirs(K, 8, 8)
    depth = -dist / np.einsum("i,ihw->hw", n, dirs)  # z-depth: ray K^-1[u,v,1] has z = 1
    assert (depth > 0).all()
    normals, ok = normals_from_depth(
        torch.tensor(depth)[None, None], torch.tensor(dirs)[None], torch.ones(1, 1, 8, 8, dtype=torch.bool)
    )
    assert ok.all()
    np.testing.assert_allclose(normals[0].numpy().reshape(3, -1).T, np.broadcast_to(n, (49, 3)), atol=1e-9)


def test_normal_loss_matches_reference():
    rng = np.random.default_rng(3)
    pred = rng.standard_normal((2, 3, 4, 4))
    gt = rng.standard_normal((2, 3, 4, 4))
    mask = rng.random((2, 1, 4, 4)) > 0.3
    total, terms = normal_loss(*(torch.tensor(a) for a in (pred, gt, mask)))
    cos = np.sum(pred * gt, axis=1) / np.linalg.norm(pred, axis=1) / np.linalg.norm(gt, axis=1)
    assert total.item() == pytest.approx(np.mean(1.0 - cos[mask[:, 0]]), rel=1e-9)
    assert terms["cos"] is total



def test_weighted_normal_loss_matches_a_per_pixel_sum():
    rng = np.random.default_rng(4)
    pred, gt = rng.standard_normal((2, 2, 3, 5, 5))
    mask = rng.random((2, 1, 5, 5)) > 0.2
    obj = rng.random((2, 1, 5, 5)) > 0.5
    total, _ = normal_loss(*(torch.tensor(a) for a in (pred, gt, mask, obj)), object_weight=4.0)
    num = den = 0.0
    for b, _, i, j in zip(*np.nonzero(mask), strict=True):  # a pixel loop, not the vectorised form
        w = 4.0 if obj[b, 0, i, j] else 1.0
        c = pred[b, :, i, j] @ gt[b, :, i, j] / np.linalg.norm(pred[b, :, i, j]) / np.linalg.norm(gt[b, :, i, j])
        num, den = num + w * (1.0 - c), den + w
    assert total.item() == pytest.approx(num / den, rel=1e-9)
    unweighted, _ = normal_loss(*(torch.tensor(a) for a in (pred, gt, mask, obj)), object_weight=1.0)
    assert unweighted.item() == pytest.approx(normal_loss(*(torch.tensor(a) for a in (pred, gt, mask)))[0].item())
    assert unweighted.item() != pytest.approx(total.item())


def test_weighted_normal_loss_of_an_empty_mask_is_zero_and_bad_weights_are_refused():
    z = torch.ones(1, 3, 4, 4, dtype=T, requires_grad=True)
    none = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    total, _ = normal_loss(z, -z.detach(), none, ~none, object_weight=3.0)
    total.backward()
    assert total.item() == 0.0 and torch.isfinite(z.grad).all()
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="object_weight"):
            normal_loss(z, z, ~none, ~none, object_weight=bad)

# ---- stage 2 ---------------------------------------------------------------------------------


def _ref_axis(pa, pc, ga):
    r = np.mean(np.abs(pa - ga)) + 1.0 - pa @ ga / np.linalg.norm(pa) / np.linalg.norm(ga)
    return r, abs(pc - np.exp(-CONFIDENCE_ALPHA * np.sum((pa - ga) ** 2)))


def _ref_stage2(p: dict, g: dict, symmetry: list[str]) -> dict[str, float]:
    """Per-instance loop, straight from the paper's formulas."""
    w = STAGE2_WEIGHTS
    acc: dict[str, list[float]] = {k: [] for k in w}
    for b, sym in enumerate(symmetry):
        acc["t"].append(np.mean(np.abs(p["t_res"][b] - g["t_res"][b])))
        acc["s"].append(np.mean(np.abs(p["s_res"][b] - g["s_res"][b])))
        r_z, c_z = _ref_axis(p["z_axis"][b], p["z_conf"][b, 0], g["z_axis"][b])
        acc["r_z"].append(r_z)
        acc["con_z"].append(c_z)
        if sym == "axial":
            continue
        candidates = [g["x_axis"][b]] + ([-g["x_axis"][b]] if sym == "two_fold" else [])
        r_x, c_x = min(
            (_ref_axis(p["x_axis"][b], p["x_conf"][b, 0], x) for x in candidates),
            key=lambda rc: w["r_x"] * rc[0] + w["con_x"] * rc[1],
        )
        acc["r_x"].append(r_x)
        acc["con_x"].append(c_x)
        acc["r_a"].append(abs(p["x_axis"][b] @ p["z_axis"][b]))
    terms = {k: float(np.mean(v)) if v else 0.0 for k, v in acc.items()}
    terms["total"] = sum(w[k] * terms[k] for k in w)
    return terms


def _random_instances(rng, names: list[str]):
    b = len(names)

    def units(k):
        a = rng.standard_normal((b, k))
        return a / np.linalg.norm(a, axis=1, keepdims=True)

    p = {"t_res": rng.standard_normal((b, 3)) * 0.02, "z_axis": units(3), "z_conf": rng.random((b, 1)),
         "x_axis": units(3), "x_conf": rng.random((b, 1)), "s_res": rng.standard_normal((b, 3)) * 0.01}
    g = {"t_res": rng.standard_normal((b, 3)) * 0.02, "z_axis": units(3), "x_axis": units(3),
         "s_res": rng.standard_normal((b, 3)) * 0.01}
    return p, g


def _torch_loss(p: dict, g: dict, names: list[str]):
    pred = Stage2Prediction(**{k: torch.tensor(v, dtype=T) for k, v in p.items()})
    ids = torch.tensor([BY_NAME[n].id for n in names])
    target = Stage2Target(**{k: torch.tensor(v, dtype=T) for k, v in g.items()}, category_id=ids)
    return stage2_loss(pred, target)


@pytest.mark.parametrize("names", [
    ["tableware", "container", "bottle", "water_cup", "tableware"],
    ["bowl", "wine_cup"],
    ["container", "container", "container"],
])
def test_stage2_terms_match_reference(names):
    rng = np.random.default_rng(len(names))
    p, g = _random_instances(rng, names)
    # Axes close to the truth (and to -x for container 0) so the confidence terms are not ~1.
    p["z_axis"] = g["z_axis"] + 0.1 * p["z_axis"]
    p["x_axis"] = (-1.0 if names[0] == "container" else 1.0) * g["x_axis"] + 0.1 * p["x_axis"]
    total, terms = _torch_loss(p, g, names)
    ref = _ref_stage2(p, g, [BY_NAME[n].symmetry for n in names])
    for k in STAGE2_WEIGHTS:
        assert terms[k].item() == pytest.approx(ref[k], rel=1e-9, abs=1e-12), k
    assert total.item() == pytest.approx(ref["total"], rel=1e-9)


def _with(g: dict, **changes) -> dict:
    return {**g, **changes}


def test_axial_ignores_x_axis():
    rng = np.random.default_rng(5)
    p, g = _random_instances(rng, ["bottle", "bowl"])
    a, terms = _torch_loss(p, g, ["bottle", "bowl"])
    b, _ = _torch_loss(p, _with(g, x_axis=rng.standard_normal((2, 3))), ["bottle", "bowl"])
    assert a.item() == b.item()
    assert terms["r_x"].item() == terms["con_x"].item() == terms["r_a"].item() == 0.0


def test_two_fold_takes_x_or_minus_x_and_none_does_not():
    rng = np.random.default_rng(6)
    p, g = _random_instances(rng, ["container"])
    p["x_axis"] = g["x_axis"] + 0.05 * p["x_axis"]
    flipped = _with(g, x_axis=-g["x_axis"])
    assert _torch_loss(p, g, ["container"])[0].item() == pytest.approx(
        _torch_loss(p, flipped, ["container"])[0].item(), rel=1e-12)
    same, _ = _torch_loss(p, g, ["tableware"])
    other, _ = _torch_loss(p, flipped, ["tableware"])
    assert other.item() > same.item() + 1.0


def test_confidence_target_is_detached_and_gradients_flow():
    rng = np.random.default_rng(7)
    p, g = _random_instances(rng, ["tableware", "container"])
    pred = Stage2Prediction(**{k: torch.tensor(v, requires_grad=True) for k, v in p.items()})
    target = Stage2Target(**{k: torch.tensor(v) for k, v in g.items()}, category_id=torch.tensor([4, 3]))
    total, terms = stage2_loss(pred, target)
    # The confidence target is detached: con_z reaches z_conf but not z_axis.
    grad_axis, grad_conf = torch.autograd.grad(
        terms["con_z"], (pred.z_axis, pred.z_conf), retain_graph=True, allow_unused=True
    )
    assert grad_axis is None and grad_conf.abs().sum() > 0
    total.backward()
    for name in ("t_res", "z_axis", "z_conf", "x_axis", "x_conf", "s_res"):
        grad = getattr(pred, name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_unknown_category_is_refused():
    p, g = _random_instances(np.random.default_rng(8), ["bottle"])
    pred = Stage2Prediction(**{k: torch.tensor(v) for k, v in p.items()})
    target = Stage2Target(**{k: torch.tensor(v) for k, v in g.items()}, category_id=torch.tensor([0]))
    with pytest.raises(InputError, match="category_id"):
        stage2_loss(pred, target)


# ---- a few optimiser steps lower each stage's loss -----------------------------------------


def _adam_lowers(net, loss_fn, steps=15) -> tuple[float, float]:
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses[0], losses[-1]


def test_adam_lowers_stage1_losses():
    torch.manual_seed(0)
    net = Stage1Net(DepthNet(4, levels=2), NormalNet(4, levels=2)).train()
    rgb, raw = torch.randn(2, 3, 16, 16), torch.rand(2, 1, 16, 16)
    gt_depth = 0.5 + 0.3 * torch.rand(2, 1, 16, 16)
    gt_normals = torch.nn.functional.normalize(torch.randn(2, 3, 16, 16), dim=1)
    mask = torch.rand(2, 1, 16, 16) > 0.2
    dirs = torch.tensor(_pix_dirs(K0, 16, 16), dtype=torch.float32).expand(2, 3, 16, 16)

    def loss():
        depth, normals = net(rgb, raw)
        return depth_loss(depth, gt_depth, mask, dirs)[0] + normal_loss(normals, gt_normals, mask)[0]

    first, last = _adam_lowers(net, loss)
    assert last < 0.8 * first


def test_adam_lowers_stage2_loss():
    torch.manual_seed(0)
    net = PointformerNet(dim=16, blocks=1, heads=2, global_dim=16, decoder_dim=16).train()
    ids = torch.tensor([1, 3, 4, 4])
    points, xyz, onehot = torch.randn(4, 32, 10), torch.randn(4, 32, 3), torch.eye(6)[ids - 1]
    p, g = _random_instances(np.random.default_rng(9), ["bottle", "container", "tableware", "tableware"])
    target = Stage2Target(**{k: torch.tensor(v, dtype=torch.float32) for k, v in g.items()}, category_id=ids)

    def loss():
        return stage2_loss(Stage2Prediction(*net(points, xyz, onehot)), target)[0]

    first, last = _adam_lowers(net, loss)
    assert last < 0.8 * first
