"""Scoring a predictions file against a ClearPose-layout dataset (docs/SPEC.md §5).

Ground truth: the annotated instances (of the six categories) of every frame of a
ClearPose-layout input that have at least one pixel in the frame's label image; an instance
that cannot be seen cannot be estimated from its mask, so it is not scored. Every other
ground-truth instance without a prediction (a failed frame, a missing line, a skipped
instance) counts as a failure at every threshold.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError, InputError
from ..io.sources import InputSource
from .axes import axis_instances, axis_report
from .report import evaluate_poses, records_from_predictions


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


def _clearpose_source(input_path: Path) -> InputSource:
    source = InputSource(input_path)
    if source.layout != "clearpose":
        raise InputError("INPUT", f"{input_path} is a generic folder; eval needs the ground truth of a "
                                  "ClearPose-layout dataset (objects.csv, metadata.mat, meshes)")
    return source


def ground_truth(input: Path | InputSource) -> tuple[list[str], list[dict[str, Any]]]:
    """Frame keys and the visible ground-truth instances of a ClearPose-layout input (a path or
    an InputSource already open on one)."""
    source = input if isinstance(input, InputSource) else _clearpose_source(input)
    records = []
    for key in source.keys():
        frame = source.load(key)
        visible = set(np.unique(frame.label).tolist())
        records += [{"frame": key, **g} for g in frame.ground_truth if g["object_id"] in visible]
    return source.keys(), records


def evaluation(input_path: Path, pred_path: Path) -> dict[str, Any]:
    """The report (PoseReport), the per-axis report (AxisReport) and the frame bookkeeping of
    one evaluation.

    Raises
    ------
    InputError
        The predictions hold a frame that is not in INPUT: they are another input's (scoring
        them would print a table of failures that says nothing), as ``predict`` refuses them.
    """
    source = _clearpose_source(input_path)
    lines = read_predictions(pred_path)
    known = set(source.keys())
    # Checked before the ground truth is read: that reads every frame.
    foreign = next((r["frame"] for r in lines if r["frame"] not in known), None)
    if foreign is not None:
        raise InputError("--pred", f"{pred_path} holds predictions of frames not in {input_path} (first: "
                                   f"{foreign!r}); give the predictions of this input")
    keys, truth = ground_truth(source)
    seen = {r["frame"] for r in lines}
    report = evaluate_poses(truth, records_from_predictions(lines))
    return {
        "report": report,
        "axes": axis_report(axis_instances(truth, lines, report)),
        "frames": len(keys),
        "failed_frames": [r["frame"] for r in lines if "error" in r],
        "missing_frames": [k for k in keys if k not in seen],
    }
