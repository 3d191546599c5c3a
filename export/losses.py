"""The paper's training losses for both stages (TransNet, Zhang et al. 2022, section 3).

Every function returns ``(total, terms)``: the scalar to minimise and a dict of its unweighted
terms (scalars, still attached to the graph so they can be logged or checked). Means are over the
pixels or instances a term applies to; a term with none of them is 0 (not NaN), so a batch
without, say, any two_fold instance trains normally.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from export.nets.normals import safe_normalize
from transnet_infer.categories import BY_ID
from transnet_infer.errors import InputError

DEPTH_SMOOTH_WEIGHT = 0.001
CONFIDENCE_ALPHA = 13.7
STAGE2_WEIGHTS: Mapping[str, float] = {
    "r_x": 8.0, "r_z": 8.0, "r_a": 4.0, "t": 8.0, "s": 8.0, "con_x": 1.0, "con_z": 1.0,
}


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (with a gradient path) where the mask is empty."""
    # where, not multiply: a non-finite value outside the mask must not leak in (0 * inf = nan).
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp(min=1).to(values.dtype)


def _instance_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, 1, 1, 1) mean of each sample's ``values`` where ``mask`` (0 for an empty mask)."""
    n = mask.sum(dim=(1, 2, 3), keepdim=True).clamp(min=1).to(values.dtype)
    return torch.where(mask, values, 0.0).sum(dim=(1, 2, 3), keepdim=True) / n


def _cosine(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    return (safe_normalize(a, dim) * safe_normalize(b, dim)).sum(dim=dim)


def _down(x: torch.Tensor) -> torch.Tensor:
    return x[:, :, 1:, :-1] - x[:, :, :-1, :-1]


def _right(x: torch.Tensor) -> torch.Tensor:
    return x[:, :, :-1, 1:] - x[:, :, :-1, :-1]


def normals_from_depth(
    depth: torch.Tensor, pix_dirs: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface normals of a depth map by finite differences of its back-projected points.

    Each pixel (i, j) becomes the 3D point ``P = depth * pix_dirs``; the normal at (i, j) is
    ``(P[i+1, j] - P[i, j]) x (P[i, j+1] - P[i, j])``, normalised. With u to the right, v down and
    z forward (OpenCV) this order points the normal toward the camera (a fronto-parallel plane
    gives (0, 0, -1)).

    Parameters
    ----------
    depth : torch.Tensor
        (B, 1, H, W) z-depth in metres (metric: a normalised depth would distort the geometry).
    pix_dirs : torch.Tensor
        (B, 3, H, W) ``K^-1 [u, v, 1]`` of each pixel centre (image coordinates of the patch
        pixels, so the crop's affine map is already applied); z component 1, not unit length.
    valid : torch.Tensor
        (B, 1, H, W) bool, pixels whose depth may be used.

    Returns
    -------
    normals : torch.Tensor
        (B, 3, H - 1, W - 1) unit normals (0 where the cross product vanishes).
    valid : torch.Tensor
        (B, 1, H - 1, W - 1) bool: the pixel and its right and lower neighbours are all valid.
    """
    pts = depth * pix_dirs
    cross = torch.linalg.cross(_down(pts), _right(pts), dim=1)
    # The cross product is ~ (depth / f)^2, tiny next to safe_normalize's eps^2; dividing by the
    # same product of the ray steps (pure geometry, never 0) brings it to ~ depth^2.
    ray_scale = torch.linalg.vector_norm(_down(pix_dirs), dim=1, keepdim=True) * torch.linalg.vector_norm(
        _right(pix_dirs), dim=1, keepdim=True
    )
    normals = safe_normalize(cross / ray_scale, dim=1)
    ok = valid[:, :, :-1, :-1] & valid[:, :, 1:, :-1] & valid[:, :, :-1, 1:]
    return normals, ok


def depth_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor,
    pix_dirs: torch.Tensor,
    smooth_weight: float = DEPTH_SMOOTH_WEIGHT,
    relief_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Depth-completion loss: MSE inside the mask + ``smooth_weight`` x normal cosine loss
    (+ ``relief_weight`` x the error of the depth's relief within each instance).

    Parameters
    ----------
    pred, gt : torch.Tensor
        (B, 1, P, P) predicted and true depth in metres (undo the per-patch normalisation of the
        network output first: the smoothness term is geometric).
    mask : torch.Tensor
        (B, 1, P, P) bool: the transparent object's pixels; those with true depth <= 0 are
        dropped here.
    pix_dirs : torch.Tensor
        (B, 3, P, P) ``K^-1 [u, v, 1]`` of the patch pixel centres, see ``normals_from_depth``.
    smooth_weight : float
        Weight of the smoothness term; the paper uses 0.001.
    relief_weight : float
        Weight of the relief term (not in the paper; 0 leaves the paper's loss).

    Returns
    -------
    total : torch.Tensor
        ``mse + smooth_weight * smooth + relief_weight * relief``.
    terms : dict
        ``mse`` (m^2, over mask pixels), ``smooth`` (mean 1 - cos between the normals of the
        predicted and of the true depth, over pixels whose finite-difference stencil lies inside
        the mask) and ``relief`` (m^2: the MSE once each sample's mean error over its mask is
        taken out, i.e. the error of the depth's offsets from the instance's mean; the MSE is
        this plus the squared mean errors, so the term weights an instance's shape against its
        distance, which stage 2 reads from the centroid only).
    """
    mask = mask & (gt > 0)  # a pixel without true depth can never count, whatever the caller passed
    err = torch.where(mask, pred - gt, 0.0)
    mse = _masked_mean(err ** 2, mask)
    n_pred, ok = normals_from_depth(pred, pix_dirs, mask)
    n_gt, _ = normals_from_depth(gt, pix_dirs, mask)
    smooth = _masked_mean(1.0 - _cosine(n_pred, n_gt, dim=1).unsqueeze(1), ok)
    relief = _masked_mean((err - _instance_mean(err, mask)) ** 2, mask)
    total = mse + smooth_weight * smooth + relief_weight * relief
    return total, {"mse": mse, "smooth": smooth, "relief": relief}


def normal_loss(
    pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, object_mask: torch.Tensor | None = None,
    object_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Normal-estimation loss: weighted mean (1 - cos) between predicted and true normals.

    Parameters
    ----------
    pred, gt : torch.Tensor
        (B, 3, P, P) normals (need not be unit: both are normalised here).
    mask : torch.Tensor
        (B, 1, P, P) bool: pixels with a valid true normal in the patch.
    object_mask : torch.Tensor, optional
        (B, 1, P, P) bool: the instance's own pixels.
    object_weight : float
        Weight of a pixel of ``object_mask`` against 1 for the rest of the patch. Stage 2 reads
        the normals inside the mask only, and there they are hardest (glass); the background
        keeps a weight so that the net still learns the context around the object.

    Returns
    -------
    total : torch.Tensor
        ``sum(w (1 - cos)) / sum(w)`` over ``mask``.
    terms : dict
        ``cos``: the total.
    """
    if not (math.isfinite(object_weight) and object_weight > 0):
        raise InputError("object_weight", f"must be finite and > 0, got {object_weight}")
    err = 1.0 - _cosine(pred, gt, dim=1).unsqueeze(1)
    if object_mask is None or object_weight == 1.0:
        cos_term = _masked_mean(err, mask)
    else:
        weight = torch.where(object_mask, object_weight, 1.0).to(err.dtype)
        # where, not multiply, as in _masked_mean; an empty mask gives 0 / tiny = 0.
        cos_term = (torch.where(mask, weight * err, 0.0).sum()
                    / torch.where(mask, weight, 0.0).sum().clamp(min=torch.finfo(err.dtype).tiny))
    return cos_term, {"cos": cos_term}


@dataclass(frozen=True)
class Stage2Prediction:
    """Stage-2 outputs in ``STAGE2_OUTPUTS`` order, so ``Stage2Prediction(*net(...))`` works."""

    t_res: torch.Tensor  # (B, 3)
    z_axis: torch.Tensor  # (B, 3) unit
    z_conf: torch.Tensor  # (B, 1) in (0, 1)
    x_axis: torch.Tensor  # (B, 3) unit
    x_conf: torch.Tensor  # (B, 1) in (0, 1)
    s_res: torch.Tensor  # (B, 3)


@dataclass(frozen=True)
class Stage2Target:
    """Ground truth of one batch of instances, in the network's residual form."""

    t_res: torch.Tensor  # (B, 3) t - t0, metres
    z_axis: torch.Tensor  # (B, 3) unit, R[:, 2]
    x_axis: torch.Tensor  # (B, 3) unit, R[:, 0]
    s_res: torch.Tensor  # (B, 3) size - category mean size, metres
    category_id: torch.Tensor  # (B,) int, 1-based SPEC ids


def _axis_terms(
    pred_axis: torch.Tensor, pred_conf: torch.Tensor, gt_axis: torch.Tensor, alpha: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-instance (L1 + 1 - cos) axis error and L1 confidence error, both (B,)."""
    r = (pred_axis - gt_axis).abs().mean(dim=1) + 1.0 - _cosine(pred_axis, gt_axis, dim=1)
    conf_target = torch.exp(-alpha * ((pred_axis - gt_axis) ** 2).sum(dim=1)).detach()
    return r, (pred_conf[:, 0] - conf_target).abs()


def symmetry_masks(category_id: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(axial, two_fold) bool masks of a (B,) tensor of 1-based category ids."""
    ids = category_id.tolist()
    unknown = sorted({i for i in ids if i not in BY_ID})
    if unknown:
        raise InputError("target.category_id", f"unknown category ids {unknown}; known {sorted(BY_ID)}")
    sym = [BY_ID[i].symmetry for i in ids]
    dev = category_id.device
    return (
        torch.tensor([s == "axial" for s in sym], dtype=torch.bool, device=dev),
        torch.tensor([s == "two_fold" for s in sym], dtype=torch.bool, device=dev),
    )


def stage2_loss(
    pred: Stage2Prediction,
    target: Stage2Target,
    weights: Mapping[str, float] = STAGE2_WEIGHTS,
    alpha: float = CONFIDENCE_ALPHA,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Pose and size loss of stage 2 with category symmetry.

    Terms, per instance, then averaged over the instances they apply to:

    - ``t``, ``s``: L1 (mean over the 3 components) of the translation and size residuals.
    - ``r_z``, ``r_x``: L1 (mean over components) + (1 - cos) between predicted and true axis.
    - ``con_z``, ``con_x``: L1 between the confidence and ``exp(-alpha |a_hat - a|^2)``
      (target detached: the confidence learns to predict the error, not to move the axis).
    - ``r_a``: ``|x_hat . z_hat|`` on the predicted axes (they should be orthogonal).

    Symmetry (docs/SPEC.md §2.4): axial instances have no defined x axis, so ``r_x``, ``con_x`` and ``r_a``
    skip them (``r_a`` only constrains x, and at inference their x is ignored: c_x = 0).
    two_fold instances take, for their x terms, the ground truth x or -x (the rotation by pi
    about z), whichever gives the smaller ``weights['r_x'] * r_x + weights['con_x'] * con_x``.

    Returns
    -------
    total : torch.Tensor
        ``sum(weights[k] * terms[k])``.
    terms : dict
        The seven unweighted terms above.
    """
    missing = sorted(set(STAGE2_WEIGHTS) - set(weights))
    if missing:
        raise InputError("weights", f"missing terms {missing}")
    axial, two_fold = symmetry_masks(target.category_id)
    has_x = ~axial
    r_z, con_z = _axis_terms(pred.z_axis, pred.z_conf, target.z_axis, alpha)
    r_x, con_x = _axis_terms(pred.x_axis, pred.x_conf, target.x_axis, alpha)
    r_xf, con_xf = _axis_terms(pred.x_axis, pred.x_conf, -target.x_axis, alpha)
    flip = two_fold & (
        weights["r_x"] * r_xf + weights["con_x"] * con_xf < weights["r_x"] * r_x + weights["con_x"] * con_x
    )
    r_x = torch.where(flip, r_xf, r_x)
    con_x = torch.where(flip, con_xf, con_x)
    terms = {
        "t": (pred.t_res - target.t_res).abs().mean(),
        "s": (pred.s_res - target.s_res).abs().mean(),
        "r_z": r_z.mean(),
        "con_z": con_z.mean(),
        "r_x": _masked_mean(r_x, has_x),
        "con_x": _masked_mean(con_x, has_x),
        "r_a": _masked_mean((pred.x_axis * pred.z_axis).sum(dim=1).abs(), has_x),
    }
    total = sum(weights[k] * v for k, v in terms.items())
    return total, terms
