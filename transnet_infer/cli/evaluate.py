"""``transnet-infer eval``: the pose report of SPEC section 5 for a predictions file.

Ground truth: the annotated instances (of the six categories) of every frame of a
ClearPose-layout input that have at least one pixel in the frame's label image; an instance
that cannot be seen cannot be estimated from its mask, so it is not scored. Every other
ground-truth instance without a prediction (a failed frame, a missing line, a skipped
instance) counts as a failure at every threshold.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from ..errors import DatasetError, InputError, MissingDependencyError, TransNetError

EXIT_OK, EXIT_USAGE = 0, 2
CURVES = (  # (curve key in the report, threshold array name, x label, file name)
    ("rotation", "rotation_deg", "rotation error threshold (degrees)", "accuracy_rotation.png"),
    ("translation", "translation_cm", "translation error threshold (cm)", "accuracy_translation.png"),
    ("iou", "iou", "3D IoU threshold (exact)", "accuracy_iou.png"),
    ("iou_nocs", "iou", "3D IoU threshold (NOCS-compatible)", "accuracy_iou_nocs.png"),
)


def read_predictions(path: Path) -> list[dict[str, Any]]:
    """Every line of a predictions.jsonl; DatasetError naming the line for a bad one."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc.strerror or exc}") from exc
    lines = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DatasetError(path, f"not JSON: {exc}", f"line {number}") from exc
        if not isinstance(record, dict) or not isinstance(record.get("frame"), str):
            raise DatasetError(path, "expected an object with a 'frame' string", f"line {number}")
        lines.append(record)
    return lines


def ground_truth(input_path: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """Frame keys and the visible ground-truth instances of a ClearPose-layout input."""
    import numpy as np

    from .sources import InputSource

    source = InputSource(input_path)
    if source.layout != "clearpose":
        raise InputError("INPUT", f"{input_path} is a generic folder; eval needs the ground truth of a "
                                  "ClearPose-layout dataset (objects.csv, metadata.mat, meshes)")
    records = []
    for key in source.keys():
        frame = source.load(key)
        visible = set(np.unique(frame.label).tolist())
        records += [{"frame": key, **g} for g in frame.ground_truth if g["object_id"] in visible]
    return source.keys(), records


def evaluation(input_path: Path, pred_path: Path) -> dict[str, Any]:
    """The report (metrics.PoseReport) and the frame bookkeeping of one evaluation."""
    from .. import metrics

    keys, truth = ground_truth(input_path)
    lines = read_predictions(pred_path)
    seen = {r["frame"] for r in lines}
    report = metrics.evaluate_poses(truth, metrics.records_from_predictions(lines))
    return {
        "report": report,
        "frames": len(keys),
        "failed_frames": [r["frame"] for r in lines if "error" in r],
        "missing_frames": [k for k in keys if k not in seen],
        "foreign_frames": sorted(seen - set(keys)),
    }


def _text(result: dict[str, Any]) -> str:
    from .. import metrics

    report = result["report"]
    exact = [k for k in metrics.METRIC_KEYS if not k.endswith("_nocs")]
    nocs = [k for k in metrics.METRIC_KEYS if k.startswith("3D") and k.endswith("_nocs")]
    parts = [
        f"{result['frames']} frames, {sum(report.counts.values())} ground-truth instances, "
        f"{sum(report.matched.values())} with a prediction; {len(result['failed_frames'])} failed frames, "
        f"{len(result['missing_frames'])} frames without a line, {len(result['foreign_frames'])} lines of frames "
        f"not in INPUT (ignored), {report.category_mismatches} category mismatches",
        "",
        "Percent of ground-truth instances within each threshold (exact 3D IoU):",
        metrics.format_pose_report(report, exact),
        "",
        "NOCS-compatible 3D IoU (legacy computation, only to compare with published tables):",
        metrics.format_pose_report(report, nocs),
    ]
    return "\n".join(parts)


def write_plots(report, folder: Path) -> list[Path]:
    """Accuracy-vs-threshold curves, per category and mean, one PNG per error kind."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependencyError("matplotlib", "plots", "eval --plots") from exc
    folder.mkdir(parents=True, exist_ok=True)
    curves = report.curves
    written = []
    for key, thresholds, xlabel, name in CURVES:
        x = getattr(curves, thresholds)
        fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
        for category, values in curves.per_category.items():
            ax.plot(x, 100 * values[key], label=category, linewidth=1)
        ax.plot(x, 100 * curves.mean[key], label="mean", color="black", linewidth=2)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("instances within threshold (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = folder / name
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def run_eval(input_path: Path, pred_path: Path, json_to: str | None = None, plots: Path | None = None) -> int:
    """Run ``eval``; prints the tables (stdout, or stderr when the JSON goes to stdout)."""
    try:
        result = evaluation(input_path, pred_path)
        table_stream = sys.stderr if json_to == "-" else sys.stdout
        print(_text(result), file=table_stream)
        if json_to is not None:
            summary = {k: v for k, v in result.items() if k != "report"}
            text = json.dumps({**summary, **result["report"].to_dict()}, indent=1)
            if json_to == "-":
                print(text)
            else:
                Path(json_to).write_text(text + "\n", encoding="utf-8")
        if plots is not None:
            for path in write_plots(result["report"], plots):
                print(f"wrote {path}", file=table_stream)
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK
