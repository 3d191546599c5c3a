"""Batch runs over datasets and folders: :func:`predict_dataset` on the local or the Ray engine.

A run writes OUT/predictions.jsonl (docs/SPEC.md §4) in input order, resumes, and reports each
failed frame without stopping the others (docs/CLI.md). Ray is imported only by a Ray run.
"""

from .options import PredictOptions, RayOptions, Summary
from .run import predict_dataset, run_predict

__all__ = ["PredictOptions", "RayOptions", "Summary", "predict_dataset", "run_predict"]
