"""A validation split of held-out training shapes, and the stage-2 checkpoint chosen on it.

One stage-2 training is a draw: another seed moves 10deg by 5-16 points at our data sizes
(docs/RESULTS.md, run 6), so the shipped stage 2 is chosen on data it was not trained on, never
on the test sets. The validation split holds out whole shapes (object ids, ``choose_val_objects``):
their instances leave stage 2's training items and its size prior, so the split measures what
the test sets measure, poses of shapes the net has not seen. ``validate`` scores a net on them;
``train_stage2`` calls it at every checkpoint and keeps the best.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from export.losses import Stage2Prediction
from transnet_infer.categories import BY_ID, CATEGORIES
from transnet_infer.errors import InputError
from transnet_infer.evaluation.axes import axis_errors_deg
from transnet_infer.evaluation.pose_errors import rotation_error_deg, translation_error_cm
from transnet_infer.pipeline.rotation import rotation_from_axes

VAL_SEED = 0x7A1  # fixed, not the training seed: every seed of a run is judged on the same shapes
ROTATION_DEG = 10.0
TRANSLATION_CM = 5.0


def choose_val_objects(categories: Mapping[int, str], per_category: int) -> frozenset[int]:
    """``per_category`` object ids of every category, drawn by a fixed seed.

    Parameters
    ----------
    categories : mapping object id -> category name
        The shapes of the training instances.
    per_category : int
        Shapes to hold out per category; each category keeps at least one for training.

    Returns
    -------
    frozenset of int
        The held-out ids: a pure function of ``categories`` and ``per_category``.
    """
    if isinstance(per_category, bool) or not isinstance(per_category, int) or per_category < 0:
        raise InputError("val_objects", f"must be an integer >= 0, got {per_category!r}")
    chosen: set[int] = set()
    for c in CATEGORIES:
        ids = sorted(i for i, name in categories.items() if name == c.name)
        if per_category and len(ids) <= per_category:
            raise InputError("val_objects", f"{per_category} of the {len(ids)} {c.name} shapes would leave none "
                                            "to train on")
        rng = np.random.default_rng([VAL_SEED, c.id])
        chosen.update(ids[k] for k in rng.permutation(len(ids))[:per_category])
    return frozenset(chosen)


@dataclass(frozen=True)
class Validation:
    """Scores of one net on the validation items.

    Attributes
    ----------
    score : float
        Mean over the categories present of the percentage within 10 degrees and 5 cm: the
        number checkpoints are chosen by.
    per_category : mapping name -> {"n", "10deg5cm", "10deg", "z_median", "x_median"}
        Percentages and median axis errors (degrees; ``x_median`` None for axial categories).
    """

    score: float
    per_category: Mapping[str, Mapping[str, float]]

    def to_dict(self) -> dict:
        return {"score": self.score, "per_category": {k: dict(v) for k, v in self.per_category.items()}}


def pose_scores(R_true: np.ndarray, t_true: np.ndarray, R_pred: np.ndarray, t_pred: np.ndarray,
                category_id: Sequence[int]) -> Validation:
    """``Validation`` of predicted poses against the truth, with each category's symmetry.

    Parameters
    ----------
    R_true, R_pred : (B, 3, 3)
    t_true, t_pred : (B, 3)
        Metres.
    category_id : (B,) 1-based ids of docs/SPEC.md §2.1.
    """
    rows: dict[str, list[tuple[bool, bool, float, float]]] = {}
    for Rt, tt, Rp, tp, cid in zip(R_true, t_true, R_pred, t_pred, category_id, strict=True):
        cat = BY_ID[int(cid)]
        rot = rotation_error_deg(Rp, Rt, cat.symmetry)
        z_err, x_err = axis_errors_deg(Rt, Rp, cat.symmetry)
        near = translation_error_cm(tp, tt) <= TRANSLATION_CM
        rows.setdefault(cat.name, []).append((rot <= ROTATION_DEG and near, rot <= ROTATION_DEG, z_err, x_err))
    per = {}
    for name, r in rows.items():
        a = np.array(r, np.float64)
        per[name] = {"n": float(len(r)), "10deg5cm": float(100.0 * a[:, 0].mean()),
                     "10deg": float(100.0 * a[:, 1].mean()),
                     "z_median": float(np.median(a[:, 2])),
                     # None, not NaN, where x is undefined: the record goes into JSON files.
                     "x_median": float(np.nanmedian(a[:, 3])) if np.isfinite(a[:, 3]).any() else None}
    if not per:
        raise InputError("validation", "no validation instances")
    return Validation(float(np.mean([v["10deg5cm"] for v in per.values()])), per)


def _chunks(n: int, size: int) -> Iterable[np.ndarray]:
    for start in range(0, n, size):
        yield np.arange(start, min(n, start + size))


def validate(forward: torch.nn.Module, dataset, batch_size: int = 32) -> Validation:
    """Score ``forward`` (a stage-2 module, or its bf16 wrapper) on every item of ``dataset``.

    ``dataset`` is a ``PointCloudDataset`` of the validation items; its epoch-0 draw of points is
    used, so a net's score is a pure function of its weights. The pose is recovered as the
    Estimator does from the network alone (``rotation_from_axes`` with the confidences, c_x = 0
    for axial categories; t0 + the translation residual); the geometric steps after stage 2
    (docs/SPEC.md §2.7) need whole frames and are left out.
    """
    R_true, t_true, R_pred, t_pred, ids = [], [], [], [], []
    was_training = forward.training
    forward.eval()
    try:
        with torch.no_grad():
            for items in _chunks(len(dataset), batch_size):
                samples = [dataset.sample(0, int(i)) for i in items]
                inputs, _ = dataset.collate(samples)
                p = Stage2Prediction(*forward(*inputs))
                cid = np.array([s["category_id"] for s in samples])
                axial = np.array([BY_ID[int(c)].symmetry == "axial" for c in cid])
                z_conf = p.z_conf[:, 0].double().numpy()
                R_pred.append(rotation_from_axes(p.z_axis.double().numpy(), p.x_axis.double().numpy(),
                                                 np.where(axial, 1.0, z_conf),
                                                 np.where(axial, 0.0, p.x_conf[:, 0].double().numpy())))
                t_pred.append(np.stack([s["t0"] for s in samples]) + p.t_res.double().numpy())
                R_true.append(np.stack([s["R"] for s in samples]))
                t_true.append(np.stack([s["t"] for s in samples]))
                ids.append(cid)
    finally:
        forward.train(was_training)
    return pose_scores(np.concatenate(R_true), np.concatenate(t_true), np.concatenate(R_pred),
                       np.concatenate(t_pred), np.concatenate(ids))
