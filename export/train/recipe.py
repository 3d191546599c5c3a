"""The one-command recipe: data -> stage 1 (depth, normals) -> stage 2 -> export -> handle -> validate -> eval.

Every step reads and writes only inside the run folder (plus the dataset root), is resumable,
and stops cleanly when its ``Budget`` runs out; ``run_step("all", ...)`` chains them under one
budget. Layout of a run folder (docs/TRAINING.md)::

    config.json              settings of the run (later invocations reuse them)
    data/                    generated dataset (unless --data-root)
    cache/train/             instance windows of the training split
    depth/ normals/          state.pt, log.jsonl, net.pt, done.json
    stage1.pt                both stage-1 nets, frozen (export.to_onnx checkpoint)
    stage2_inputs/           precomputed stage-1 outputs of the training patches
    stage2_inputs_gt/        their ground-truth depth and normals (--stage2-inputs ground_truth)
    stage2<suffix>/          state.pt, log.jsonl, stage2.pt, done.json
    models<suffix>/          stage1.onnx, stage2.onnx, handle.onnx, manifest.json
    handle/                  the handle net's masks (data.npz), train/, handle.pt, validation.json
    val<suffix>/             predictions.jsonl, metrics.json on the validation split (--val-objects)
    eval<suffix>/            predictions.jsonl, metrics.json

The suffix names a stage-2 variant: ``_<embedding>`` for another embedding than the
Pointformer, ``_<features>`` for another feature set, ``_gt`` for a stage 2 trained on
ground-truth depth and normals (``variant_suffix``).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from export.losses import DEPTH_SMOOTH_WEIGHT
from export.nets.point_inputs import masked_for_export
from export.to_onnx import export_models, load_checkpoint
from export.train import stage1 as s1
from export.train import stage2 as s2
from export.train.augment import AugmentConfig
from export.train.data import (
    CacheSettings,
    InstanceWindow,
    NormConstants,
    PatchDataset,
    PatchGeometry,
    build_instance_cache,
    load_index,
    load_windows,
    resolve_split,
    split_refs,
)
from export.train.loop import (
    Budget,
    StopFlag,
    atomic_write_json,
    log,
    read_json,
    resume_records,
)
from export.train.report import step_report
from export.train.validation import VAL_SEED, choose_val_objects
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import DatasetError, InputError
from transnet_infer.io import ClearPoseDataset, category_mean_sizes

STEPS = ("data", "stage1", "stage2", "export", "handle", "validate", "eval", "report", "all")
CONFIG_FILE = "config.json"
DEFAULT_RUN_DIR = Path("~/.cache/transnet-infer/run")


@dataclass(frozen=True)
class RecipeConfig:
    """Every setting of a run, with the default recipe's values (docs/TRAINING.md)."""

    # data
    data_root: str | None = None
    train_sets: tuple[str, ...] | None = None
    test_sets: tuple[str, ...] | None = None
    scenes: int = 150
    test_scenes: int = 30
    frames: int = 4
    width: int = 320
    height: int = 240
    spp: int = 24
    workers: int = 2
    synth_seed: int = 0
    # crops (manifest constants) and the instance cache
    patch_size: int = 128
    crop_scale: float = 1.2
    min_crop_px: int = 16
    context: float = 2.0
    min_mask_px: int = 16
    # training
    seed: int = 0
    threads: int = 2
    augment: bool = True
    depth_dropout: float = 0.3
    checkpoint_every: int = 200
    precision: str = "fp32"
    depth_epochs: int = 8
    depth_batch: int = 8
    depth_lr: float = 1e-3
    depth_smooth_weight: float = DEPTH_SMOOTH_WEIGHT
    depth_relief_weight: float = 0.0
    normals_epochs: int = 8
    normals_batch: int = 8
    normals_lr: float = 1e-3
    normals_object_weight: float = 1.0
    stage2_views: int = 2
    stage2_epochs: int = 6
    stage2_batch: int = 16
    stage2_lr: float = 3e-4
    num_points: int = 512
    features: str = "full"
    embedding: str = "pointformer"
    stage2_inputs: str = "estimated"
    stage2_input_norm: str = "none"
    stage2_oversample: Mapping[str, int] | None = None
    val_objects: int = 0
    # nets (None: the nets' default widths)
    depth_width: int | None = None
    normals_width: int | None = None
    stage2_net: Mapping[str, Any] | None = None
    stage1_init: str | None = None
    stage2_init: str | None = None
    # the handle graph (export.silhouette; no categories: none): meshes per category, views of each
    handle_categories: tuple[str, ...] = ("tableware", "container")
    handle_meshes: int = 3000
    handle_views: int = 20
    handle_epochs: int = 8
    handle_batch: int = 128

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RecipeConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError("config", f"unknown settings {unknown}")
        d = dict(d)
        for key in ("train_sets", "test_sets", "handle_categories"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        return cls(**d)


@dataclass(frozen=True)
class Run:
    """A run folder and its settings."""

    dir: Path
    config: RecipeConfig
    command: str

    @property
    def data_root(self) -> Path:
        return Path(self.config.data_root).expanduser() if self.config.data_root else self.dir / "data"

    def variant(self, name: str) -> Path:
        """``<name>`` for the Pointformer on the full feature set and stage 1's outputs; ``_<embedding>``
        is added for another embedding, ``_<features>`` for another feature set and ``_gt`` for a
        stage 2 trained on ground-truth depth and normals."""
        c = self.config
        return self.dir / (name + s2.variant_suffix(c.features, c.stage2_inputs, c.embedding))


def open_run(run_dir: str | os.PathLike, overrides: Mapping[str, Any], command: str) -> Run:
    """Settings: the defaults, then the run's ``config.json``, then ``overrides``; saved back."""
    run_dir = Path(run_dir).expanduser()
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CONFIG_FILE
    stored = read_json(path) if path.exists() else {}
    config = RecipeConfig.from_dict({**RecipeConfig().to_dict(), **stored, **overrides})
    atomic_write_json(path, config.to_dict())
    return Run(run_dir, config, command)


# ---------------------------------------------------------------- pieces shared by steps


def _geometry(c: RecipeConfig) -> PatchGeometry:
    return PatchGeometry(c.patch_size, c.crop_scale, c.min_crop_px)


def _augment(c: RecipeConfig) -> AugmentConfig:
    base = AugmentConfig() if c.augment else AugmentConfig.off()
    return replace(base, depth_dropout=c.depth_dropout)


def _cache_settings(c: RecipeConfig) -> CacheSettings:
    n = NormConstants()
    return CacheSettings(c.crop_scale, c.min_crop_px, c.context, n.range_min, n.range_max, c.min_mask_px)


SYNTH_CONFIG = "synth_config.json"  # written by export.synth at a generated root


def _synth_config(root: Path) -> dict[str, Any] | None:
    path = root / SYNTH_CONFIG
    return read_json(path) if path.is_file() else None


def _data_description(run: Run) -> str:
    c = run.config
    if not c.data_root:
        return (f"export.synth seed {c.synth_seed}: {c.scenes} train / {c.test_scenes} test scenes x {c.frames} "
                f"frames, {c.width}x{c.height}, {c.spp} spp")
    split = resolve_split(run.data_root, "train", c.train_sets)
    text = f"dataset {c.data_root}, training sets {list(split.sets)}"
    synth = _synth_config(run.data_root)
    if synth is not None:
        # A generated root: say how to render it again (scenes are a pure function of seed and
        # index). Counted from the cache, not the folder: a render may still be adding scenes.
        scenes = {tuple(key.split("/")[:2]) for key in load_index(run.dir / "cache" / "train").frames}
        counts = {s: sum(1 for set_name, _ in scenes if set_name == s) for s in split.sets}
        text += (f"; generated by export.synth seed {synth['seed']}, {synth['width']}x{synth['height']}, "
                 f"{synth['spp']} spp, {synth['frames']} frames per scene, scenes per set {counts}")
    return text


def _data_seed(run: Run) -> int | None:
    if not run.config.data_root:
        return run.config.synth_seed
    synth = _synth_config(run.data_root)
    return None if synth is None else synth["seed"]


def _data_fingerprint(run: Run) -> dict[str, Any]:
    index = load_index(run.dir / "cache" / "train")
    out = {"root": index.root, "sets": list(index.split.sets), "instances": index.instances,
           "cache": index.settings.to_dict()}
    if run.config.val_objects:  # left out at 0: runs begun before the split existed resume
        out["val_objects"] = run.config.val_objects
    return out


def val_objects(run: Run, windows: Sequence[InstanceWindow]) -> frozenset[int]:
    """The object ids held out as the validation split (``RecipeConfig.val_objects`` per
    category), drawn from the shapes of ``windows`` (the run's cached training instances)."""
    if not run.config.val_objects:
        return frozenset()
    return choose_val_objects({w.object_id: w.category for w in windows}, run.config.val_objects)


def training_mean_sizes(run: Run, held_out: frozenset[int] = frozenset()) -> dict[str, list[float]]:
    """Category mean sizes over the meshes of the training instances only (the size prior), less
    the ``held_out`` shapes of the validation split."""
    index = load_index(run.dir / "cache" / "train")
    sizes = category_mean_sizes(run.data_root, object_ids=[i for i in index.object_ids if i not in held_out])
    missing = [c.name for c in CATEGORIES if c.name not in sizes]
    if missing:
        raise DatasetError(run.dir / "cache" / "train", f"no training instance of categories {missing}: "
                                                        "the models need a size prior for every category")
    return {k: [float(x) for x in v] for k, v in sizes.items()}


def _provenance(run: Run) -> dict[str, Any]:
    c = run.config
    return {"data_seed": _data_seed(run), "data": _data_description(run),
            "command": run.command, "train_seed": c.seed}


# ---------------------------------------------------------------- steps


def synth_command(root: Path, split: str, scenes: int, c: RecipeConfig) -> list[str]:
    """The ``export.synth`` command that renders (or completes) scenes 0..scenes-1 of a split."""
    return [sys.executable, "-m", "export.synth", "--out", str(root), "--split", split, "--scenes", str(scenes),
            "--frames", str(c.frames), "--seed", str(c.synth_seed), "--width", str(c.width), "--height",
            str(c.height), "--spp", str(c.spp), "--workers", str(c.workers), "--no-progress"]


def synth(root: Path, split: str, scenes: int, c: RecipeConfig) -> None:
    """Run ``export.synth`` in a child process (a renderer crash cannot take the run down)."""
    cmd = synth_command(root, split, scenes, c)
    status = subprocess.run(cmd).returncode
    if status:
        raise DatasetError(root, f"export.synth exited with status {status}: {shlex.join(cmd)}")


def step_data(run: Run, budget: Budget, stop: StopFlag) -> bool:
    """Generate the sets (unless --data-root) and build the training instance cache."""
    c = run.config
    if not c.data_root:
        chunk = 2 * c.workers
        for split, total in (("train", c.scenes), ("test", c.test_scenes)):
            done = 0
            while done < total:
                n = min(total, done + chunk)
                t0 = time.perf_counter()
                synth(run.data_root, split, n, c)
                log(f"data: {split} scenes 0..{n - 1} present ({time.perf_counter() - t0:.0f} s)")
                done = n
                if done < total and (stop.requested or not budget.allows(time.perf_counter() - t0)):
                    log("data: out of time; rerun to continue rendering")
                    return False
    index = build_instance_cache(run.data_root, resolve_split(run.data_root, "train", c.train_sets),
                                 run.dir / "cache" / "train", _cache_settings(c), budget)
    if index is None:
        log("data: out of time while caching; rerun to continue")
        return False
    log(f"data: {index.instances} training instances in {len(index.frames)} frames")
    return True


def _stage1_settings(c: RecipeConfig, net: str) -> s1.Stage1Settings:
    prefix = "depth" if net == "depth" else "normals"
    extra = ({"object_weight": c.normals_object_weight} if net == "normals"
             else {"smooth_weight": c.depth_smooth_weight, "relief_weight": c.depth_relief_weight})
    return replace(s1.DEFAULTS[net], epochs=getattr(c, f"{prefix}_epochs"), batch_size=getattr(c, f"{prefix}_batch"),
                   lr=getattr(c, f"{prefix}_lr"), width=getattr(c, f"{prefix}_width"), seed=c.seed,
                   checkpoint_every=c.checkpoint_every, precision=c.precision, init=c.stage1_init, **extra)


def step_stage1(run: Run, budget: Budget, stop: StopFlag, max_steps: int | None = None,
                nets: tuple[str, ...] | None = None) -> bool:
    """Train the depth net, then the normal net, then freeze both into ``stage1.pt``.

    ``nets`` trains only those (two processes can then train the two nets side by side, one
    core each); the freeze waits until both are done.
    """
    c = run.config
    windows = load_windows(run.dir / "cache" / "train")
    held_out = val_objects(run, windows)
    dataset = PatchDataset([w for w in windows if w.object_id not in held_out], _geometry(c), _augment(c), c.seed)
    fingerprint = _data_fingerprint(run)
    for net in nets or s1.NETS:
        settings = _stage1_settings(c, net)
        outcome = s1.train_stage1(run.dir / net, dataset, settings, NormConstants(), budget, fingerprint,
                                  max_steps=max_steps, stop=stop)
        log(f"stage1 {net}: step {outcome.step}/{outcome.total_steps} ({outcome.steps_run} this call, "
             f"{outcome.seconds:.0f} s)")
        if not outcome.finished:
            return False
    if any(not (run.dir / net / s1.NET_FILE).exists() for net in s1.NETS):
        log("stage1: waiting for the other net; run the stage1 step again once it is trained")
        return False
    if not (run.dir / "stage1.pt").exists():
        nets = [s1.load_net(run.dir / net / s1.NET_FILE, net) for net in s1.NETS]
        s1.freeze_stage1(*nets, run.dir / "stage1.pt", {
            **_provenance(run), "settings": {net: asdict(_stage1_settings(c, net)) for net in s1.NETS}})
    return True


def _stage2_settings(c: RecipeConfig) -> s2.Stage2Settings:
    return s2.Stage2Settings(epochs=c.stage2_epochs, batch_size=c.stage2_batch, lr=c.stage2_lr,
                             num_points=c.num_points, features=c.features, embedding=c.embedding,
                             net=c.stage2_net, seed=c.seed,
                             checkpoint_every=c.checkpoint_every, init=c.stage2_init, precision=c.precision,
                             input_norm=c.stage2_input_norm, oversample=c.stage2_oversample,
                             val_objects=c.val_objects)


def step_stage2(run: Run, budget: Budget, stop: StopFlag, max_steps: int | None = None) -> bool:
    """Precompute the frozen stage-1 outputs once, then train stage 2 on them."""
    c = run.config
    gt = c.stage2_inputs == "ground_truth"
    stage1 = None if gt else load_checkpoint(run.dir / "stage1.pt", "stage1")[0]
    inputs = run.dir / ("stage2_inputs_gt" if gt else "stage2_inputs")
    windows = load_windows(run.dir / "cache" / "train")
    # Another seed than stage 1's: the views are fresh augmentations, not stage 1's first epochs.
    views = PatchDataset(windows, _geometry(c), _augment(c), c.seed + 1)
    torch.set_grad_enabled(False)
    try:
        complete = s2.precompute_inputs(windows, stage1, inputs, views, NormConstants(), c.stage2_views, budget,
                                        source=c.stage2_inputs)
    finally:
        torch.set_grad_enabled(True)
    if not complete:
        log("stage2: out of time while precomputing stage-1 outputs; rerun to continue")
        return False
    held_out = val_objects(run, windows)
    sizes = training_mean_sizes(run, held_out)
    dataset = s2.PointCloudDataset(inputs, sizes, c.num_points, c.seed, c.patch_size, c.stage2_oversample,
                                   objects=(held_out, True) if held_out else None)
    # The validation draw is fixed (VAL_SEED), not the training seed's: seeds are compared on it.
    validation = s2.PointCloudDataset(inputs, sizes, c.num_points, VAL_SEED, c.patch_size,
                                      objects=(held_out, False)) if held_out else None
    outcome = s2.train_stage2(run.variant("stage2"), dataset, _stage2_settings(c), budget,
                              {**_data_fingerprint(run), "views": c.stage2_views}, _provenance(run),
                              max_steps=max_steps, stop=stop, validation=validation)
    log(f"stage2 ({c.features}): step {outcome.step}/{outcome.total_steps} ({outcome.steps_run} this call, "
         f"{outcome.seconds:.0f} s)")
    return outcome.finished


def step_export(run: Run, budget: Budget, stop: StopFlag) -> bool:
    """ONNX graphs + manifest of the trained nets, mean sizes of the training instances."""
    c = run.config
    stage1, train1 = load_checkpoint(run.dir / "stage1.pt", "stage1")
    stage2, train2 = load_checkpoint(run.variant("stage2") / s2.CHECKPOINT_FILE, "stage2")
    norm = NormConstants()
    manifest = export_models(
        run.variant("models"), stage1,
        masked_for_export(stage2, train2["active_features"], train2.get("input_norm", "none")),
        patch_size=c.patch_size, num_points=c.num_points, mean_sizes=train2["mean_sizes"],
        # Data provenance is read afresh from the data root: checkpoints of older runs may lack it.
        provenance={"trained": True, "data_seed": _data_seed(run), "data": _data_description(run),
                    "command": run.command, "active_point_features": train2["active_features"],
                    "stage2_inputs": c.stage2_inputs, "stage2_embedding": train2.get("embedding", "pointformer"),
                    "training": {"stage1": train1, "stage2": train2}},
        crop_scale=c.crop_scale, min_crop_px=c.min_crop_px, rgb_mean=norm.rgb_mean, rgb_std=norm.rgb_std,
        depth_norm=norm.depth_norm(), run_dir=run.dir,
    )
    log(f"export: wrote {manifest}")
    return True


def step_handle(run: Run, budget: Budget, stop: StopFlag) -> bool:
    """The handle graph of ``export.silhouette`` (it needs no rendered data): its masks in
    ``RUN/handle/``, its training there (resumable), its validation table, and its entry in the
    model folder that the export step wrote. One graph serves every variant of the run."""
    from export import silhouette as sil

    c = run.config
    if not c.handle_categories:
        log("handle: no categories, no graph")
        return True
    folder = run.dir / "handle"
    view = sil.ViewSettings()
    data = sil.DataSettings(c.seed, c.handle_meshes, c.handle_views, max(1, c.handle_meshes // 10),
                            max(1, c.handle_views // 2), tuple(c.handle_categories))
    sil.write_data(folder, data, view, c.workers)
    settings = replace(sil.TrainSettings(), epochs=c.handle_epochs, batch_size=c.handle_batch, seed=c.seed,
                       checkpoint_every=c.checkpoint_every)
    if not sil.train(folder, settings, view, budget, stop).finished:
        return False
    table = sil.evaluate(folder, sil.DEFAULT_WINDOW)
    (folder / "validation.json").write_text(json.dumps(table, indent=1) + "\n")
    log("handle: within 10 degrees " + ", ".join(f"{k} {v['0']['within10']:.1f} %" for k, v in table.items()))
    log(f"handle: wrote {sil.add_to_models(run.variant('models'), folder, command=run.command)}")
    return True


def _estimate_and_score(run: Run, refs, out: Path, held_out: frozenset[int] | None, budget: Budget,
                        stop: StopFlag, name: str, seed: int):
    """The Estimator (point draws of ``seed``) over ``refs`` -> ``out/predictions.jsonl``
    (resumable), then the pose report; None when it stopped early. ``held_out``: only those
    objects are estimated and scored (the validation split inside training frames); None: every
    instance."""
    from transnet_infer.estimator import Estimator
    from transnet_infer.evaluation import PoseRecord, evaluate_poses

    c = run.config
    out.mkdir(parents=True, exist_ok=True)
    pred_path = out / "predictions.jsonl"
    done = resume_records(pred_path)
    estimator = Estimator(run.variant("models"), threads=c.threads, seed=seed)
    ds = ClearPoseDataset(run.data_root, load_true=False)
    gt = []
    with open(pred_path, "a") as f:
        for ref in refs:
            frame = ds.load(ref)
            # As `transnet-infer eval`: an instance with no pixel in the label image is not scored.
            visible = set(np.unique(frame.label).tolist())
            scored = [i for i in frame.instances
                      if i.object_id in visible and (held_out is None or i.object_id in held_out)]
            gt.extend(PoseRecord.make(frame.key, i.object_id, i.category, i.R, i.t, i.size) for i in scored)
            if frame.key in done:
                continue
            if stop.requested or not budget.allows(5.0):
                log(f"{name}: out of time; rerun to continue")
                return None
            categories = {i.object_id: i.category for i in (frame.instances if held_out is None else scored)}
            try:
                record = estimator.estimate(frame.rgb, frame.depth, frame.K, frame.label, categories).to_dict(frame.key)
            except InputError as exc:
                record = {"frame": frame.key, "objects": [], "error": str(exc)}
            done[frame.key] = record
            f.write(json.dumps(record) + "\n")
            f.flush()
    preds = [{"frame": r["frame"], **o} for r in done.values() for o in r["objects"]]
    report = evaluate_poses(gt, preds)
    metrics = {k: v for k, v in report.to_dict().items() if k != "instances"}
    log(f"{name} ({c.features}): {len(done)} frames, mean " +
        ", ".join(f"{k} {v:.1f}" for k, v in report.mean.items() if np.isfinite(v)))
    return report, metrics


def step_eval(run: Run, budget: Budget, stop: StopFlag) -> bool:
    """Estimator over the test split -> predictions.jsonl (resumable), then the pose report."""
    c = run.config
    out = run.variant("eval")
    result = _estimate_and_score(run, split_refs(run.data_root, resolve_split(run.data_root, "test", c.test_sets)),
                                 out, None, budget, stop, "eval", c.seed)
    if result is None:
        return False
    atomic_write_json(out / "metrics.json", result[1])
    return True


def validation_score(mean: Mapping[str, float]) -> float:
    """One number per model folder to choose among runs by: the mean of the pose report's mean
    metrics (every threshold of docs/SPEC.md §5, none preferred)."""
    values = [v for v in mean.values() if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def step_validate(run: Run, budget: Budget, stop: StopFlag) -> bool:
    """The exported models through the whole Estimator on the validation split's instances, in
    their training frames -> ``val<suffix>/`` (predictions.jsonl, metrics.json with ``score``)."""
    if not run.config.val_objects:
        log("validate: no validation split in this run (--val-objects 0); nothing to do")
        return True
    windows = load_windows(run.dir / "cache" / "train")
    held_out = val_objects(run, windows)
    keys = {w.key for w in windows if w.object_id in held_out}
    refs = [r for r in split_refs(run.data_root, resolve_split(run.data_root, "train", run.config.train_sets))
            if r.key in keys]
    out = run.variant("val")
    # One draw of points for every run (the Estimator's default seed, not the run's): runs of
    # other seeds are compared on the same draws.
    result = _estimate_and_score(run, refs, out, held_out, budget, stop, "validate", 0)
    if result is None:
        return False
    report, metrics = result
    score = validation_score(report.mean)
    atomic_write_json(out / "metrics.json", {"score": score, "objects": sorted(held_out), **metrics})
    log(f"validate: score {score:.2f} (mean of the mean metrics) on {len(refs)} frames")
    return True


def run_step(step: str, run: Run, budget: Budget, max_steps: int | None = None,
             nets: tuple[str, ...] | None = None) -> bool:
    """Run one step (or ``all``); True when it finished, False when it stopped early.

    ``nets`` restricts the stage1 step to some of its nets (see ``step_stage1``).
    """
    if step not in STEPS:
        raise InputError("step", f"must be one of {STEPS}, got {step!r}")
    torch.set_num_threads(run.config.threads)
    chain: tuple[str, ...] = (step,)
    if step == "all":
        # The report sets the variants beside the full features: a variant's run leaves it to that one.
        main = (run.config.features == "full" and run.config.stage2_inputs == "estimated"
                and run.config.embedding == "pointformer")
        chain = ("data", "stage1", "stage2", "export", "handle", "validate", "eval") + (("report",) if main else ())
    with StopFlag() as stop:
        for name in chain:
            fn = {"data": step_data, "stage1": step_stage1, "stage2": step_stage2, "export": step_export,
                  "handle": step_handle, "validate": step_validate, "eval": step_eval, "report": step_report}[name]
            kwargs = {"max_steps": max_steps} if name in ("stage1", "stage2") else {}
            if name == "stage1":
                kwargs["nets"] = nets
            if not fn(run, budget, stop, **kwargs):
                return False
    return True
