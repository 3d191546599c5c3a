"""Evaluation (docs/SPEC.md §5, docs/METRICS.md): pose errors, exact and NOCS-compatible 3D IoU,
the pose report with NOCS-style average precision, depth and normal metrics, tables, and scoring
a predictions file against a dataset. Only numpy; the plots import matplotlib when asked for.
"""

from .iou import box_iou, intersection_volume, iou_3d
from .nocs_iou import iou_3d_nocs
from .pixels import DepthAccumulator, DepthMetrics, NormalAccumulator, NormalMetrics
from .pose_errors import AXIAL_STEPS, Box, rotation_error_deg, symmetry_of, translation_error_cm
from .report import (
    IOU_CURVE,
    METRIC_KEYS,
    ROTATION_CURVE_DEG,
    TRANSLATION_CURVE_CM,
    AccuracyCurves,
    InstanceErrors,
    PoseRecord,
    PoseReport,
    average_precision,
    evaluate_poses,
    instance_errors,
    records_from_predictions,
)
from .tables import format_pixel_metrics, format_pose_report, markdown_table

__all__ = [
    "AXIAL_STEPS",
    "IOU_CURVE",
    "METRIC_KEYS",
    "ROTATION_CURVE_DEG",
    "TRANSLATION_CURVE_CM",
    "AccuracyCurves",
    "Box",
    "DepthAccumulator",
    "DepthMetrics",
    "InstanceErrors",
    "NormalAccumulator",
    "NormalMetrics",
    "PoseRecord",
    "PoseReport",
    "average_precision",
    "box_iou",
    "evaluate_poses",
    "format_pixel_metrics",
    "format_pose_report",
    "instance_errors",
    "intersection_volume",
    "iou_3d",
    "iou_3d_nocs",
    "markdown_table",
    "records_from_predictions",
    "rotation_error_deg",
    "symmetry_of",
    "translation_error_cm",
]
