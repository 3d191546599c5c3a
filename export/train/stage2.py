"""Stage-2 training on the frozen stage-1 nets' outputs (as in the paper).

1. ``precompute_inputs`` crops ``views`` augmented patches per training instance once, runs the
   frozen ``Stage1Net`` on them and stores RGB, completed depth, normals, the crop mask and the
   box (one folder of ``.npy`` files per chunk, renamed into place whole: resumable; loaded
   memory-mapped).
2. ``PointCloudDataset`` samples fresh points every epoch with the runtime's
   ``sample_indices`` / ``point_cloud`` / ``translation_prior`` from the pixels the Estimator
   would sample (crop mask, completed depth > 0, finite normals), and forms the targets
   ``t - t0``, the z and x axes, and ``size - mean size`` (training-instance means).
3. ``train_stage2``: AdamW with linear warm-up and cosine annealing (the paper's Ranger is not
   in torch), ``stage2_loss`` with symmetry.

Feature variants: ``FEATURE_SETS`` names the active point features; the others are multiplied
by 0 inside ``MaskedStage2`` — at training and, because the wrapper is what gets exported, in
the stage-2 graph too, so the runtime needs no change to run a variant. The embedding
(``Stage2Settings.embedding``, a key of ``export.nets.STAGE2_NETS``) is the net's own choice:
the graph's inputs and outputs are the same for all.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from export.losses import Stage2Prediction, Stage2Target, stage2_loss
from export.nets import STAGE2_NETS
from export.nets.point_inputs import (
    FEATURE_SETS,
    INPUT_NORMS,
    NORMALIZED_DIM,
    MaskedStage2,
)
from export.to_onnx import load_checkpoint, save_checkpoint
from export.train.data import InstanceWindow, NormConstants, PatchDataset
from export.train.loop import (
    DONE_FILE,
    Budget,
    LoopOutcome,
    LoopSpec,
    LossLog,
    StopFlag,
    atomic_torch_save,
    atomic_write_json,
    read_json,
    read_log,
    run_loop,
    warmup_cosine,
)
from export.train.stage1 import predict_stage1
from export.train.validation import validate
from transnet_infer.categories import BY_NAME, CATEGORIES
from transnet_infer.errors import InputError, ModelError
from transnet_infer.pipeline.crop import CropBox
from transnet_infer.pipeline.points import point_cloud, sample_indices, translation_prior

CHECKPOINT_FILE = "stage2.pt"
_INPUT_FIELDS = ("rgb", "depth", "normals", "mask", "box", "K", "R", "t", "size", "category_id", "object_id",
                 "window", "valid")


# ---------------------------------------------------------------- targets


@dataclass(frozen=True)
class Targets:
    """Stage-2 targets of a batch, numpy (see ``export.losses.Stage2Target``)."""

    t_res: np.ndarray  # (B, 3) t - t0
    z_axis: np.ndarray  # (B, 3) R[:, 2]
    x_axis: np.ndarray  # (B, 3) R[:, 0]
    s_res: np.ndarray  # (B, 3) size - mean size
    category_id: np.ndarray  # (B,) 1-based

    def to_torch(self) -> Stage2Target:
        f = torch.from_numpy
        return Stage2Target(f(self.t_res.astype(np.float32)), f(self.z_axis.astype(np.float32)),
                            f(self.x_axis.astype(np.float32)), f(self.s_res.astype(np.float32)),
                            f(self.category_id.astype(np.int64)))


def stage2_targets(R: np.ndarray, t: np.ndarray, size: np.ndarray, category_id: np.ndarray, t0: np.ndarray,
                   mean_sizes: Mapping[str, Sequence[float]]) -> Targets:
    """Residual targets of B instances.

    Parameters
    ----------
    R : (B, 3, 3)
        Object to camera rotations (columns: the object's x, y, z axes).
    t : (B, 3)
        Box centres, camera frame (m).
    size : (B, 3)
        Box extents (m).
    category_id : (B,) int
    t0 : (B, 3)
        Translation priors (centroids of the sampled points).
    mean_sizes : mapping category name -> (3,)
        Size priors (the manifest's mean sizes: means over the training instances).
    """
    category_id = np.asarray(category_id, np.int64)
    try:
        s0 = np.array([mean_sizes[CATEGORIES[c - 1].name] for c in category_id], np.float64).reshape(-1, 3)
    except KeyError as exc:
        raise InputError("mean_sizes", f"no mean size for category {exc.args[0]!r}") from None
    R = np.asarray(R, np.float64)
    return Targets(np.asarray(t, np.float64) - t0, R[:, :, 2], R[:, :, 0], np.asarray(size, np.float64) - s0,
                   category_id)


# ---------------------------------------------------------------- precomputed stage-1 outputs


STAGE2_INPUTS = ("estimated", "ground_truth")


def variant_suffix(features: str, stage2_inputs: str, embedding: str = "pointformer") -> str:
    """The folder suffix of a stage-2 variant in a run folder: ``_<embedding>`` for another
    embedding than the Pointformer, ``_<features>`` for another feature set, ``_gt`` for a
    stage 2 trained on ground-truth inputs (e.g. ``_gcn_depth_only``)."""
    return (("" if embedding == "pointformer" else f"_{embedding}") + ("" if features == "full" else f"_{features}")
            + ("_gt" if stage2_inputs == "ground_truth" else ""))


def precompute_inputs(
    windows: Sequence[InstanceWindow], stage1, out_dir: str | os.PathLike, dataset: PatchDataset,
    norm: NormConstants, views: int, budget: Budget | None = None, chunk: int = 64, source: str = "estimated",
) -> bool:
    """Depth and normals of ``views`` augmented patches of every instance, for stage 2.

    ``source`` "estimated" runs the frozen stage-1 net once over the patches; "ground_truth"
    takes the patches' true depth and normals instead (``stage1`` is then unused: the paper's
    stage 2 trained on ground-truth inputs, its Table 6). View v of item i is
    ``dataset.patch(v, i)`` (the seed of ``dataset`` fixes it); chunks of ``chunk`` items are
    written as folders of ``.npy`` files renamed into place whole, so an interrupted run resumes
    with the missing chunks. Returns False when the budget ran out.
    """
    if source not in STAGE2_INPUTS:
        raise InputError("stage2_inputs", f"must be one of {STAGE2_INPUTS}, got {source!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for v in range(views):
        for start in range(0, len(windows), chunk):
            final = out_dir / f"v{v:02d}_{start:07d}"
            if final.exists():
                continue
            if budget is not None and not budget.allows(5.0):
                return False
            items = range(start, min(start + chunk, len(windows)))
            patches = [dataset.patch(v, i) for i in items]
            if source == "ground_truth":
                depth = np.stack([q.depth_true for q in patches])
                normals = np.stack([q.normals_true for q in patches])
            else:
                depth, normals = predict_stage1(stage1, patches, norm)
            ws = [windows[i] for i in items]
            ok = _sampleable(np.stack([q.mask for q in patches]), depth, normals)
            arrays = {
                "rgb": np.stack([q.rgb for q in patches]), "depth": depth.astype(np.float32),
                "normals": normals.astype(np.float32), "mask": np.stack([q.mask for q in patches]),
                "box": np.array([[q.box.cx, q.box.cy, q.box.side] for q in patches], np.float64),
                "K": np.stack([q.K for q in patches]), "R": np.stack([w.R for w in ws]),
                "t": np.stack([w.t for w in ws]), "size": np.stack([w.size for w in ws]),
                "category_id": np.array([BY_NAME[w.category].id for w in ws], np.int64),
                "object_id": np.array([w.object_id for w in ws], np.int64),
                "window": np.array(list(items), np.int64),
                "valid": ok.reshape(len(ws), -1).any(axis=1),
            }
            tmp = out_dir / f".{final.name}.{os.getpid()}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            for name, a in arrays.items():
                np.save(tmp / f"{name}.npy", a)
            os.replace(tmp, final)
    return True


def _sampleable(mask: np.ndarray, depth: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The pixels the Estimator samples: in the crop mask, completed depth > 0, all finite."""
    return mask & (depth > 0) & np.isfinite(depth) & np.isfinite(normals).all(axis=-1)


class PointCloudDataset:
    """Stage-2 samples from precomputed stage-1 outputs, fresh points every epoch.

    Items are the (view, instance) pairs with at least one sampleable pixel; a category given a
    repeat count r in ``repeats`` has each of its pairs r times (appended after all the pairs, so
    every other item keeps its index and its points). Each copy draws its own points.

    Parameters
    ----------
    inputs_dir : path
        Folder written by ``precompute_inputs``.
    mean_sizes : mapping category name -> (3,)
    num_points : int
    seed : int
        Point sampling seed.
    patch_size : int
    repeats : mapping category name -> int, optional
        Oversampling (``check_repeats``); categories not named appear once.
    objects : (collection of int, bool), optional
        (ids, held_out): with held_out False only the instances of those object ids are items,
        with True all but them (the validation split: ``export.train.validation``).
    """

    def __init__(self, inputs_dir: str | os.PathLike, mean_sizes: Mapping[str, Sequence[float]], num_points: int,
                 seed: int, patch_size: int, repeats: Mapping[str, int] | None = None,
                 objects: tuple[Collection[int], bool] | None = None):
        chunks = sorted(Path(inputs_dir).glob("v*_*"))
        if not chunks:
            raise InputError("inputs_dir", f"{inputs_dir} holds no precomputed stage-1 outputs")
        self.arrays = [{name: np.load(c / f"{name}.npy", mmap_mode="r") for name in _INPUT_FIELDS} for c in chunks]
        keep = [np.asarray(a["valid"], bool) for a in self.arrays]
        if objects is not None:
            ids, held_out = np.array(sorted(objects[0]), np.int64), objects[1]
            keep = [k & (np.isin(a["object_id"], ids) != held_out) for k, a in zip(keep, self.arrays, strict=True)]
        base = [(k, j) for k, ok in enumerate(keep) for j in np.flatnonzero(ok)]
        if not base:
            raise InputError("objects", f"no instance of {inputs_dir} is among the items asked for")
        times = {BY_NAME[name].id: r for name, r in check_repeats(repeats).items()}
        extra = [(k, j) for k, j in base for _ in range(times.get(int(self.arrays[k]["category_id"][j]), 1) - 1)]
        self.items = base + extra
        self.mean_sizes = {k: tuple(float(x) for x in v) for k, v in mean_sizes.items()}
        self.num_points = num_points
        self.seed = seed
        self.patch_size = patch_size

    def __len__(self) -> int:
        return len(self.items)

    def object_ids(self) -> set[int]:
        """The object ids of the items."""
        return {int(self.arrays[k]["object_id"][j]) for k, j in self.items}

    def sample(self, epoch: int, item: int) -> dict[str, np.ndarray]:
        """Points, centred xyz, prior t0 and the pose fields of one item in one epoch."""
        k, j = self.items[item]
        a = self.arrays[k]
        depth, normals = np.asarray(a["depth"][j]), np.asarray(a["normals"][j])
        ok = _sampleable(np.asarray(a["mask"][j]), depth, normals)
        seed = int(np.random.default_rng([self.seed, 0x5A3, epoch]).integers(2**62))
        idx = sample_indices(ok, self.num_points, seed, item)
        cx, cy, side = a["box"][j]
        u, v = CropBox(float(cx), float(cy), float(side), self.patch_size).patch_pixel_centres()
        features, xyz = point_cloud(np.asarray(a["rgb"][j]), depth, normals, u, v, np.asarray(a["K"][j]), idx)
        t0 = translation_prior(xyz)
        return {"points": features, "xyz": (xyz - t0).astype(np.float32), "t0": t0, "R": np.asarray(a["R"][j]),
                "t": np.asarray(a["t"][j]), "size": np.asarray(a["size"][j]),
                "category_id": int(a["category_id"][j])}

    def batch(self, epoch: int, items: Sequence[int]) -> tuple[tuple[torch.Tensor, ...], Targets]:
        """((points, xyz, one-hot), targets) of a batch."""
        return self.collate([self.sample(epoch, int(i)) for i in items])

    def collate(self, s: Sequence[Mapping[str, Any]]) -> tuple[tuple[torch.Tensor, ...], Targets]:
        """((points, xyz, one-hot), targets) of samples drawn by ``sample``."""
        cat = np.array([x["category_id"] for x in s])
        onehot = np.zeros((len(s), len(CATEGORIES)), np.float32)
        onehot[np.arange(len(s)), cat - 1] = 1.0
        targets = stage2_targets(np.stack([x["R"] for x in s]), np.stack([x["t"] for x in s]),
                                 np.stack([x["size"] for x in s]), cat, np.stack([x["t0"] for x in s]),
                                 self.mean_sizes)
        inputs = (torch.from_numpy(np.stack([x["points"] for x in s])),
                  torch.from_numpy(np.stack([x["xyz"] for x in s])), torch.from_numpy(onehot))
        return inputs, targets


def check_repeats(repeats: Mapping[str, int] | None) -> dict[str, int]:
    """The oversampling table as a dict: category names of docs/SPEC.md §2.1 -> integers >= 1."""
    if repeats is None:
        return {}
    if not isinstance(repeats, Mapping):
        raise InputError("oversample", f"must map category names to repeat counts, got {repeats!r}")
    unknown = sorted(set(repeats) - set(BY_NAME))
    if unknown:
        raise InputError("oversample", f"unknown categories {unknown}; known {sorted(BY_NAME)}")
    bad = {k: v for k, v in repeats.items() if isinstance(v, bool) or not isinstance(v, int) or v < 1}
    if bad:
        raise InputError("oversample", f"repeat counts must be integers >= 1, got {bad}")
    return dict(repeats)


# ---------------------------------------------------------------- training


@dataclass(frozen=True)
class Stage2Settings:
    """Hyperparameters of the stage-2 training.

    Attributes
    ----------
    epochs, batch_size : int
    lr, weight_decay : float
        AdamW peak learning rate and decoupled weight decay.
    warmup : float
        Fraction of the steps spent in the linear warm-up (then cosine annealing to 0).
    num_points : int
        N, points per instance.
    features : str
        Key of ``FEATURE_SETS``.
    embedding : str
        Key of ``export.nets.STAGE2_NETS``: "pointformer" (``PointformerNet``) or "gcn"
        (``GCN3DNet``).
    net : mapping
        Arguments of the embedding's net (empty: its defaults).
    seed : int
    checkpoint_every : int
    init : str or None
        ``stage2.pt`` of an earlier training whose weights start this one (fine-tuning, e.g.
        after stage 1 changed); its net and point features must be this training's.
    precision : {"fp32", "bf16"}
        Arithmetic of the forward passes (``export.train.loop.LoopSpec``).
    input_norm : str
        Key of ``INPUT_NORMS``.
    oversample : mapping category name -> int, optional
        How many times each instance of a category is seen per epoch (``PointCloudDataset``
        ``repeats``); None: once each.
    val_objects : int
        Shapes per category held out as the validation split (``export.train.validation``);
        with 0 (no split) ``stage2.pt`` holds the last step's weights, else the weights of the
        checkpoint that scored best on it.
    """

    epochs: int = 30
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 1e-2
    warmup: float = 0.05
    num_points: int = 512
    features: str = "full"
    embedding: str = "pointformer"
    net: Mapping[str, Any] | None = None
    seed: int = 0
    checkpoint_every: int = 100
    init: str | None = None
    precision: str = "fp32"
    input_norm: str = "none"
    oversample: Mapping[str, int] | None = None
    val_objects: int = 0

    def __post_init__(self):
        check_repeats(self.oversample)
        if isinstance(self.val_objects, bool) or not isinstance(self.val_objects, int) or self.val_objects < 0:
            raise InputError("val_objects", f"must be an integer >= 0, got {self.val_objects!r}")
        if self.features not in FEATURE_SETS:
            raise InputError("features", f"must be one of {sorted(FEATURE_SETS)}, got {self.features!r}")
        if self.input_norm not in INPUT_NORMS:
            raise InputError("input_norm", f"must be one of {INPUT_NORMS}, got {self.input_norm!r}")
        if self.embedding not in STAGE2_NETS:
            raise InputError("embedding", f"must be one of {sorted(STAGE2_NETS)}, got {self.embedding!r}")
        if not 0 <= self.warmup < 1:
            raise InputError("warmup", f"must be a fraction in [0, 1), got {self.warmup}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["net"] = dict(self.net or {})
        # Left out at their defaults: the resume fingerprints of the runs begun before there was a
        # choice stay valid.
        if self.embedding == "pointformer":
            del d["embedding"]
        if self.oversample is None:
            del d["oversample"]
        else:
            d["oversample"] = dict(self.oversample)
        if not self.val_objects:
            del d["val_objects"]
        return d


def build_model(settings: Stage2Settings) -> MaskedStage2:
    """A fresh model, or one holding the weights of ``settings.init``."""
    torch.manual_seed(settings.seed)
    net_args = dict(settings.net or {})
    if settings.input_norm == "instance":
        net_args["point_dim"] = NORMALIZED_DIM
    try:
        net = STAGE2_NETS[settings.embedding](**net_args)
    except TypeError as exc:  # e.g. a run folder's Pointformer widths given to the 3D-GCN
        raise InputError("stage2_net", f"not arguments of the {settings.embedding!r} net: {exc}") from None
    model = MaskedStage2(net, FEATURE_SETS[settings.features], settings.input_norm)
    if settings.init is not None:
        start, provenance = load_checkpoint(settings.init, "stage2")
        if start.config != model.net.config:
            raise InputError("init", f"{settings.init} holds a net {start.config}, this training builds "
                                     f"{model.net.config}")
        if tuple(provenance.get("active_features", ())) != tuple(model.active):
            raise InputError("init", f"{settings.init} was trained on features {provenance.get('active_features')}, "
                                     f"this training uses {list(model.active)}")
        trained_norm = provenance.get("input_norm", "none")
        if trained_norm != settings.input_norm:
            raise InputError("init", f"{settings.init} was trained with input_norm {trained_norm!r}, this training "
                                     f"uses {settings.input_norm!r}")
        model.net.load_state_dict(start.state_dict())
    return model


def stage2_step_loss(model: nn.Module, batch):
    inputs, targets = batch
    return stage2_loss(Stage2Prediction(*model(*inputs)), targets.to_torch())


def train_stage2(
    out_dir: str | os.PathLike, dataset: PointCloudDataset, settings: Stage2Settings, budget: Budget,
    data_fingerprint: Mapping[str, Any], provenance: Mapping[str, Any], *, max_steps: int | None = None,
    stop: StopFlag | None = None, validation: PointCloudDataset | None = None,
) -> LoopOutcome:
    """Train (or resume) stage 2 in ``out_dir``; writes ``stage2.pt`` (``save_checkpoint`` of the
    inner stage-2 net, provenance with ``embedding``, ``active_features``, ``input_norm`` and
    ``mean_sizes``) and ``done.json`` when finished.

    With a ``validation`` dataset (required when ``settings.val_objects`` > 0, refused otherwise)
    every checkpoint is scored on it (``validation.validate``, one line per step in
    ``val.jsonl``), the best one's weights are kept in ``best.pt``, and ``stage2.pt`` holds them,
    its provenance the scores (``validation``); ``last.pt`` holds the last step's weights."""
    out_dir = Path(out_dir)
    if (validation is None) != (settings.val_objects == 0):
        raise InputError("validation", f"val_objects {settings.val_objects} needs a validation dataset, and only then")
    if (out_dir / DONE_FILE).exists():
        done = read_json(out_dir / DONE_FILE)
        return LoopOutcome(True, done["step"], done["step"], 0.0, 0)
    model = build_model(settings)
    spec = LoopSpec(settings.epochs, settings.batch_size, settings.seed, settings.checkpoint_every, {
        "settings": settings.to_dict(), "data": dict(data_fingerprint), "mean_sizes": dataset.mean_sizes,
        "items": len(dataset),
    }, settings.precision)
    total = settings.epochs * spec.steps_per_epoch(len(dataset))
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    schedule = functools.partial(warmup_cosine, total=total, warmup=max(1, round(settings.warmup * total)))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    keeper = None if validation is None else BestCheckpoint(out_dir, model, validation)
    outcome = run_loop(out_dir, model, optimizer, scheduler, len(dataset), dataset.batch, stage2_step_loss, spec,
                       budget, max_steps=max_steps, stop=stop,
                       on_checkpoint=None if keeper is None else keeper.checkpoint)
    if outcome.finished:
        record = {
            **provenance, "embedding": model.net.embedding, "active_features": list(model.active),
            "input_norm": model.input_norm,
            "mean_sizes": dataset.mean_sizes,
            "num_points": settings.num_points, "settings": settings.to_dict(),
        }
        if keeper is not None:
            # The last step's weights stay at hand (last.pt) beside the chosen ones.
            _save_stage2(model.net, out_dir / LAST_FILE, {**record, "validation": keeper.summary(last=True)})
            model.net.load_state_dict(keeper.best_state())
            record["validation"] = keeper.summary()
        _save_stage2(model.net, out_dir / CHECKPOINT_FILE, record)
        atomic_write_json(out_dir / DONE_FILE, {"step": outcome.step, "settings": settings.to_dict()})
    return outcome


def _save_stage2(net: nn.Module, path: Path, provenance: Mapping[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_checkpoint(tmp, net, "stage2", provenance)
    os.replace(tmp, path)


VAL_LOG = "val.jsonl"
BEST_FILE = "best.pt"
LAST_FILE = "last.pt"


class BestCheckpoint:
    """``run_loop``'s checkpoint hook: scores the model on the validation items and keeps the
    weights of the best-scoring step (the earliest among equals) in ``best.pt``.

    Idempotent per step, as the hook must be: a step already in ``val.jsonl`` is not scored
    again, and the log is cut back to the resumed step on the first call.
    """

    def __init__(self, out_dir: Path, model: MaskedStage2, dataset: PointCloudDataset,
                 score: Callable[[nn.Module, PointCloudDataset], Any] = validate):
        self.out_dir, self.model, self.dataset = Path(out_dir), model, dataset
        self.score = score
        self.records: list[dict[str, Any]] | None = None  # val.jsonl's, once cut back on the first call

    def checkpoint(self, step: int) -> None:
        if self.records is None:
            LossLog(self.out_dir / VAL_LOG, step).close()  # drops the lines after the resumed step
            self.records = read_log(self.out_dir / VAL_LOG)
        if any(r["step"] == step for r in self.records):
            return
        result = self.score(self.model, self.dataset)
        best = self.best()
        record = {"step": step, **result.to_dict()}
        if best is None or record["score"] > best["score"]:
            atomic_torch_save({"step": step, "model": self.model.net.state_dict()}, self.out_dir / BEST_FILE)
        with open(self.out_dir / VAL_LOG, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
        self.records.append(record)

    def best(self) -> dict[str, Any] | None:
        """The best record so far (the earliest of equal scores), or None."""
        return max(self.records or (), key=lambda r: (r["score"], -r["step"]), default=None)

    def best_state(self) -> dict[str, torch.Tensor]:
        saved = torch.load(self.out_dir / BEST_FILE, map_location="cpu", weights_only=True)
        want = self.best()
        if want is None or saved["step"] != want["step"]:
            raise ModelError(self.out_dir / BEST_FILE, f"holds step {saved['step']}, {VAL_LOG} chose "
                                                       f"{None if want is None else want['step']}")
        return saved["model"]

    def summary(self, last: bool = False) -> dict[str, Any]:
        """What the provenance of ``stage2.pt`` (or, with ``last``, of ``last.pt``) records of the
        choice: the step its weights are from, its scores, and the best and last steps'."""
        best, final = self.best(), self.records[-1]
        own = final if last else best
        return {"step": own["step"], "score": own["score"], "per_category": own["per_category"],
                "selected_step": best["step"], "selected_score": best["score"],
                "last_step": final["step"], "last_score": final["score"],
                "objects": sorted(int(i) for i in self.dataset.object_ids())}
