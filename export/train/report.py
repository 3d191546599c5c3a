"""The report step: the paper's experiments on the held-out test split of a run.

One pass over the test frames (ground-truth masks as input, as in the paper) runs every
configuration of :data:`CONFIGS` whose models the run has, and stage 1 alone for the pixel
metrics. It writes to ``<run>/report/``:

    frames.jsonl     per frame: every configuration's predictions and the frame's pixel sums
                     (the step resumes from it)
    report.json      the pose reports (per category and mean) and the pixel metrics
    tables.md        Tables 1, 2, 3, 4-5, 6, the per-category rows, the per-axis errors and how
                     well the confidences rank them (TransNet EST/EST and GT/GT), and, where the
                     models have a stage1_int8 graph, its accuracy beside fp32 (docs/PERFORMANCE.md)
    plots/*.png      accuracy against the rotation, translation and IoU thresholds (TransNet EST/EST)

Depth and normal metrics are pooled over the pixels of the instance masks in the 128 x 128
stage-1 patches, ground truth cropped with the same nearest-neighbour resampling as the raw
depth; "raw" scores the sensor's depth as it is (a missing pixel is an error of its whole depth).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from export.train.data import resolve_split, split_refs
from export.train.loop import Budget, StopFlag, atomic_write_json, log, resume_records
from export.train.stage2 import variant_suffix
from transnet_infer.errors import InputError
from transnet_infer.evaluation import (
    DepthAccumulator,
    NormalAccumulator,
    PoseRecord,
    evaluate_poses,
    format_pixel_metrics,
    format_pose_report,
    markdown_table,
)
from transnet_infer.evaluation.axes import axis_instances, axis_report, format_axis_report
from transnet_infer.io import ClearPoseDataset
from transnet_infer.pipeline import crop

FRAMES_FILE = "frames.jsonl"
TABLE1_KEYS = ("3D25", "3D50", "3D75", "3D25_nocs", "3D50_nocs", "3D75_nocs",
               "5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm")
TABLE6_KEYS = (*TABLE1_KEYS, "5deg", "10deg", "2cm", "5cm", "10cm")


@dataclass(frozen=True)
class Config:
    """One way to run stage 2: the point features it was trained on, and where depth and normals come from."""

    features: str
    depth: str  # "EST": stage 1's completed depth; "GT": the ground-truth depth
    normals: str  # "EST" or "GT"
    precision: str = "fp32"  # of stage 1 ("int8": the models' stage1_int8 graph)
    trained_on: str = "estimated"  # what stage 2 was trained on (the recipe's --stage2-inputs)
    embedding: str = "pointformer"  # stage 2's point embedding (the recipe's --embedding)

    @property
    def name(self) -> str:
        return f"{self.models}:{self.depth}/{self.normals}"

    @property
    def models(self) -> str:
        """Key of the estimator: the embedding (but the Pointformer), the feature variant, what its
        stage 2 trained on, its stage-1 precision."""
        return (("" if self.embedding == "pointformer" else f"{self.embedding}-") + self.features
                + ("-gt" if self.trained_on == "ground_truth" else "") + ("-int8" if self.precision == "int8" else ""))

    @property
    def folder(self) -> str:
        """The run's models folder of this configuration."""
        return "models" + variant_suffix(self.features, self.trained_on, self.embedding)


TRANSNET = Config("full", "EST", "EST")
TRANSNET_INT8 = Config("full", "EST", "EST", "int8")
TRAINED_ON_GT = Config("full", "GT", "GT", trained_on="ground_truth")
# The paper's Table 1 baseline, GPV-Pose: a 3D-GCN on the back-projected completed depth.
GPV_POSE_STYLE = Config("depth_only", "EST", "EST", embedding="gcn")
# Table 2: the embeddings on depth, RGB and rays (no normals), each trained and tested on
# ground-truth depth (the normals, masked out, are stage 1's) and on stage 1's depth.
TABLE2 = {(embedding, depth): Config("no_normals", depth, "EST", trained_on="ground_truth" if depth == "GT" else
                                     "estimated", embedding=embedding)
          for embedding in ("pointformer", "gcn") for depth in ("GT", "EST")}
CONFIGS = (TRANSNET, Config("full", "GT", "GT"), Config("full", "GT", "EST"), Config("full", "EST", "GT"),
           Config("no_normals", "EST", "EST"), Config("depth_only", "EST", "EST"), TRANSNET_INT8, TRAINED_ON_GT,
           GPV_POSE_STYLE, TABLE2["pointformer", "GT"], TABLE2["gcn", "GT"], TABLE2["gcn", "EST"])
# Pixel metrics: (name, estimator key, what is scored)
PIXEL_SETS = (("depth_raw", "full", "raw"), ("depth_completed", "full", "depth"), ("normals", "full", "normals"),
              ("depth_completed_int8", "full-int8", "depth"), ("normals_int8", "full-int8", "normals"))


def frame_record(frame, estimators: Mapping[str, Any], configs: tuple[Config, ...]) -> dict[str, Any]:
    """Every configuration's predictions on one frame and the frame's pooled pixel sums."""
    visible = set(np.unique(frame.label).tolist())
    categories = {i.object_id: i.category for i in frame.instances if i.object_id in visible}
    record: dict[str, Any] = {"frame": frame.key, "predictions": {}, "errors": {}}
    for c in configs:
        given = {}
        if c.depth == "GT":
            given["completed_depth"] = frame.depth_true
        if c.normals == "GT":
            given["normals"] = frame.normals
        try:
            estimate = estimators[c.models].estimate(frame.rgb, frame.depth, frame.K, frame.label, categories,
                                                       **given)
        except InputError as exc:
            record["predictions"][c.name] = []
            record["errors"][c.name] = str(exc)
            continue
        record["predictions"][c.name] = estimate.to_dict(frame.key)["objects"]
    record["pixels"] = {}
    for key in sorted({key for _, key, _ in PIXEL_SETS if key in estimators}):
        patches, _ = estimators[key].stage1(frame.rgb, frame.depth, frame.label, categories)
        for name, k, scored in PIXEL_SETS:
            if k != key:
                continue
            acc = NormalAccumulator() if scored == "normals" else DepthAccumulator()
            for p in patches:
                if scored == "normals":
                    acc.add(p.normals, crop.crop_patch(frame.normals, p.box, cv2.INTER_NEAREST), p.mask)
                else:
                    depth_true = crop.crop_patch(frame.depth_true, p.box, cv2.INTER_NEAREST)
                    acc.add(p.raw_depth if scored == "raw" else p.completed_depth, depth_true, p.mask)
            record["pixels"][name] = acc.state()
    record["ground_truth"] = [
        {"object_id": i.object_id, "category": i.category, "R": np.asarray(i.R).tolist(),
         "t": np.asarray(i.t).tolist(), "size": np.asarray(i.size).tolist()}
        for i in frame.instances if i.object_id in visible
    ]
    return record


def summarize(records: list[dict[str, Any]], configs: tuple[Config, ...]):
    """The pose report and the per-axis report of each configuration, and the pooled pixel
    metrics of the records."""
    gt = [PoseRecord.make(r["frame"], g["object_id"], g["category"], g["R"], g["t"], g["size"])
          for r in records for g in r["ground_truth"]]
    truth = [{"frame": r["frame"], **g} for r in records for g in r["ground_truth"]]
    reports, axes = {}, {}
    for c in configs:
        preds = [{"frame": r["frame"], **o} for r in records for o in r["predictions"][c.name]]
        reports[c.name] = evaluate_poses(gt, preds)
        lines = [{"frame": r["frame"], "objects": r["predictions"][c.name]} for r in records]
        axes[c.name] = axis_report(axis_instances(truth, lines, reports[c.name]))
    pixels = {}
    for name, _, scored in PIXEL_SETS:
        if not records or name not in records[0]["pixels"]:
            continue
        cls = NormalAccumulator if scored == "normals" else DepthAccumulator
        total = cls()
        for r in records:
            total.merge(cls.from_state(r["pixels"][name]))
        pixels[name] = total.result()
    return reports, axes, pixels


def _row(label: str, report, keys) -> list[str]:
    return [label, *(f"{report.mean[k]:.1f}" for k in keys)]


def tables(reports: Mapping[str, Any], axes: Mapping[str, Any], pixels: Mapping[str, Any]) -> str:
    """The Markdown of the report's tables (mean over categories, percent of instances)."""
    def have(*names: str) -> bool:
        return all(n in reports for n in names)

    parts = []
    baseline, no_normals = Config("depth_only", "EST", "EST").name, Config("no_normals", "EST", "EST").name
    baselines = [("GPV-Pose-style baseline (3D-GCN, depth only)", GPV_POSE_STYLE.name),
                 ("depth-only baseline (Pointformer)", baseline)]
    baselines = [(label, name) for label, name in baselines if name in reports]
    if have(TRANSNET.name) and baselines:
        parts += ["Table 1: TransNet against the baselines on completed depth alone (EST/EST)", "",
                  markdown_table(["method", *TABLE1_KEYS],
                                 [_row("TransNet", reports[TRANSNET.name], TABLE1_KEYS)]
                                 + [_row(label, reports[name], TABLE1_KEYS) for label, name in baselines]), ""]
    table2 = [(f"{'3D-GCN' if e == 'gcn' else 'Pointformer'}, {'ground-truth' if d == 'GT' else 'estimated'} depth",
               c.name) for (e, d), c in TABLE2.items() if c.name in reports]
    if table2:
        parts += ["Table 2: the point embedding, on depth, RGB and rays (no normals); stage 2 trained and tested "
                  "on ground-truth or on estimated depth", "",
                  markdown_table(["embedding, depth", *TABLE1_KEYS],
                                 [_row(label, reports[name], TABLE1_KEYS) for label, name in table2]), ""]
    if have(TRANSNET.name, no_normals):
        parts += ["Table 3: the generalized point cloud with and without normals (EST/EST)", "",
                  markdown_table(["point features", *TABLE1_KEYS],
                                 [_row("RGB, depth, normals, rays", reports[TRANSNET.name], TABLE1_KEYS),
                                  _row("RGB, depth, rays (no normals)", reports[no_normals], TABLE1_KEYS)]), ""]
    parts += ["Tables 4 and 5: depth inside the instance masks; normals", "",
              format_pixel_metrics(depth={"raw sensor": pixels["depth_raw"],
                                          "completed (stage 1)": pixels["depth_completed"]},
                                   normals={"estimated (stage 1)": pixels["normals"]}), ""]
    combos = [c for c in CONFIGS if c.features == "full" and c.precision == "fp32" and c.name in reports]
    parts += ["Table 6: stage 2 fed ground-truth (GT) or estimated (EST) depth / normals (trained on stage 1's "
              "outputs unless the row says otherwise)", "",
              markdown_table(["depth / normals", *TABLE6_KEYS],
                             [_row(f"{c.depth}/{c.normals}" + (", trained on GT" if c.trained_on == "ground_truth"
                                                              else ""), reports[c.name], TABLE6_KEYS)
                              for c in combos]), ""]
    if have(TRANSNET.name, TRANSNET_INT8.name) and "depth_completed_int8" in pixels:
        fp32, int8 = pixels["depth_completed"], pixels["depth_completed_int8"]
        parts += ["int8 stage 1 against fp32 (EST/EST)", "",
                  markdown_table(["stage 1", *TABLE1_KEYS, "depth MAE (m)", "normals MAE (rad)"],
                                 [_row("fp32", reports[TRANSNET.name], TABLE1_KEYS)
                                  + [f"{fp32.mae_m:.4f}", f"{pixels['normals'].mae_rad:.4f}"],
                                  _row("int8", reports[TRANSNET_INT8.name], TABLE1_KEYS)
                                  + [f"{int8.mae_m:.4f}", f"{pixels['normals_int8'].mae_rad:.4f}"]]),
                  f"\nDepth MAE change fp32 -> int8: {100 * (int8.mae_m / fp32.mae_m - 1):+.1f} %", ""]
    if TRANSNET.name in reports:
        parts += ["Per category: TransNet EST/EST", "", format_pose_report(reports[TRANSNET.name], TABLE6_KEYS), ""]
    for c in (TRANSNET, Config("full", "GT", "GT"), TRAINED_ON_GT):
        if c.name in axes:
            trained = ", stage 2 trained on GT" if c.trained_on == "ground_truth" else ""
            parts += [f"Per axis: TransNet {c.depth}/{c.normals}{trained} (x of two_fold categories up to x or -x; "
                      "AUROC of each confidence for its axis within 10 deg, and of the instance confidence for "
                      "10deg5cm)",
                      "", format_axis_report(axes[c.name]), ""]
    return "\n".join(parts)


def step_report(run, budget: Budget, stop: StopFlag) -> bool:
    """Run the report over the run's test split (resumable); False when it stopped early."""
    from transnet_infer.estimator import Estimator
    from transnet_infer.evaluation.plots import write_plots

    c = run.config
    out = run.dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    folders = {cfg.models: cfg.folder for cfg in CONFIGS if cfg.precision == "fp32"}
    available = {key for key, folder in folders.items() if (run.dir / folder / "manifest.json").exists()}
    if TRANSNET.models not in available:
        raise InputError("--run-dir", f"{run.dir} has no exported models/ yet: run the export step first")
    for key in sorted(set(folders) - available):
        log(f"report: no {folders[key]}/ in the run: its rows are left out")
    estimators = {key: Estimator(run.dir / folders[key], threads=c.threads, seed=c.seed) for key in available}
    if estimators[TRANSNET.models].manifest.stage1_int8 is not None:
        estimators[TRANSNET_INT8.models] = Estimator(run.dir / TRANSNET.folder, threads=c.threads, seed=c.seed,
                                                     precision="int8")
    configs = tuple(cfg for cfg in CONFIGS if cfg.models in estimators)
    path = out / FRAMES_FILE
    # Frames of an earlier report that lacked a configuration (models exported since) are redone.
    pixel_sets = {name for name, key, _ in PIXEL_SETS if key in estimators}
    done = resume_records(path, lambda r: all(cfg.name in r["predictions"] for cfg in configs)
                          and pixel_sets <= set(r["pixels"]))
    ds = ClearPoseDataset(run.data_root, load_true=True)
    refs = split_refs(run.data_root, resolve_split(run.data_root, "test", c.test_sets))
    with open(path, "a") as f:
        for ref in refs:
            if ref.key in done:
                continue
            if stop.requested or not budget.allows(10.0):
                log(f"report: out of time after {len(done)} of {len(refs)} frames; rerun to continue")
                return False
            frame = ds.load(ref)
            done[frame.key] = record = frame_record(frame, estimators, configs)
            f.write(json.dumps(record) + "\n")
            f.flush()
    records = list(done.values())
    reports, axes, pixels = summarize(records, configs)
    atomic_write_json(out / "report.json", {
        "frames": len(records), "models": {key: folders[key] for key in sorted(available)},
        "configurations": [cfg.name for cfg in configs],
        "poses": {name: {k: v for k, v in r.to_dict().items() if k != "instances"} for name, r in reports.items()},
        "axes": {name: a.to_dict() for name, a in axes.items()},
        "pixels": {name: m.to_dict() for name, m in pixels.items()},
    })
    text = tables(reports, axes, pixels)
    (out / "tables.md").write_text(text)
    write_plots(reports[TRANSNET.name], out / "plots")
    log(f"report: {len(records)} frames -> {out}")
    print(text)
    return True
