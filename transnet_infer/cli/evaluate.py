"""``transnet-infer eval``: the pose report of docs/SPEC.md §5.6 for a predictions file.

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

from ..errors import EXIT_OK, EXIT_USAGE, TransNetError


def _text(result: dict[str, Any]) -> str:
    from .. import evaluation as metrics
    from ..evaluation.axes import format_axis_report

    report = result["report"]
    exact = [k for k in metrics.METRIC_KEYS if not k.endswith("_nocs")]
    nocs = [k for k in metrics.METRIC_KEYS if k.startswith("3D") and k.endswith("_nocs")]
    parts = [
        f"{result['frames']} frames, {sum(report.counts.values())} ground-truth instances, "
        f"{sum(report.matched.values())} with a prediction; {len(result['failed_frames'])} failed frames, "
        f"{len(result['missing_frames'])} frames without a line, {report.category_mismatches} category mismatches",
        "",
        "Percent of ground-truth instances within each threshold (exact 3D IoU):",
        metrics.format_pose_report(report, exact),
        "",
        "NOCS-compatible 3D IoU (legacy computation, only to compare with published tables):",
        metrics.format_pose_report(report, nocs),
        "",
        "NOCS-style average precision (percent) of the predictions ranked by score, same thresholds "
        "(docs/METRICS.md):",
        _ap_table(report, exact),
        "",
        _ap_table(report, nocs),
        "",
        "Per axis (matched instances; x of two_fold categories up to x or -x, none for axial ones) and how "
        "well the confidences rank the errors (AUROC: 0.5 chance, 1 perfect):",
        format_axis_report(result["axes"]),
    ]
    return "\n".join(parts)


def _ap_table(report, keys: list[str]) -> str:
    from ..evaluation.tables import markdown_table

    rows = [[c, *(f"{d[k]:.1f}" for k in keys)] for c, d in report.ap_per_category.items()]
    rows.append(["mean", *(f"{report.ap_mean[k]:.1f}" for k in keys)])
    return markdown_table(["AP", *keys], rows)


def run_eval(input_path: Path, pred_path: Path, json_to: str | None = None, plots: Path | None = None) -> int:
    """Run ``eval``; prints the tables (stdout, or stderr when the JSON goes to stdout)."""
    try:
        from ..evaluation.dataset import evaluation
        from ..evaluation.plots import write_plots

        result = evaluation(input_path, pred_path)
        table_stream = sys.stderr if json_to == "-" else sys.stdout
        print(_text(result), file=table_stream)
        if json_to is not None:
            summary = {k: v for k, v in result.items() if k not in ("report", "axes")}
            text = json.dumps({**summary, **result["report"].to_dict(), "axes": result["axes"].to_dict()}, indent=1)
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
