"""``transnet-infer check``: run the bundled example scene and verify the answers.

Verified: every frame is estimated (no error line) with every visible annotated instance; every
number is finite; every R is a proper rotation; and each estimate is near its ground truth
within the bounds below, which are generous on purpose (the shipped models are small and trained
on synthetic data): the check catches a broken installation (wrong models, wrong units, a
broken graph or provider), not a small loss of accuracy. The measured errors are printed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from ..errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE, DatasetError, TransNetError
from ..geometry import rotation_problem

# The example scene installs as this package (pyproject.toml: examples/synthetic_scene).
EXAMPLE_PACKAGE = "transnet_infer.bundled_example"
# Bounds of the check, per instance. Translation: the distance of box centres.
MAX_TRANSLATION_CM = 10.0
# Rotation (symmetry-aware, docs/SPEC.md §5.2): the median over instances must stay below this.
MAX_MEDIAN_ROTATION_DEG = 45.0
# A proper rotation within float rounding: max |R R^T - I| and |det R - 1|.
ROTATION_TOLERANCE = 1e-6


def bundled_example() -> Path:
    """The example scene shipped with the package: ``transnet_infer.bundled_example`` when
    installed (a wheel or an editable install), else ``examples/synthetic_scene`` of a checkout.

    Raises
    ------
    DatasetError
        Neither holds objects.csv: the package was installed without its example.
    """
    import importlib.util

    spec = importlib.util.find_spec(EXAMPLE_PACKAGE)
    for location in (spec.submodule_search_locations or []) if spec is not None else []:
        if (Path(location) / "objects.csv").is_file():
            return Path(location)
    checkout = Path(__file__).resolve().parents[2] / "examples" / "synthetic_scene"
    if (checkout / "objects.csv").is_file():
        return checkout
    raise DatasetError(checkout, f"no bundled example scene (neither the package {EXAMPLE_PACKAGE} nor this "
                                 "folder holds objects.csv); reinstall the package or give --example DIR")


def verify(lines: list[dict[str, Any]], truth: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """Per-instance errors of predictions against ground truth, and the problems found.

    Parameters
    ----------
    lines : list of dict
        predictions.jsonl lines.
    truth : list of dict
        Visible ground-truth instances (frame, object_id, category, R, t, size).
    """
    import numpy as np

    from .. import evaluation as metrics

    problems = [f"{r['frame']}: {r['error']}" for r in lines if "error" in r]
    predicted = {(r["frame"], o["object_id"]): o for r in lines for o in r.get("objects", ())}
    for (frame, object_id), o in predicted.items():
        values = np.concatenate([np.ravel(o["R"]), o["t"], o["size"]]).astype(np.float64)
        if not np.isfinite(values).all():
            problems.append(f"{frame} #{object_id}: non-finite numbers")
            continue
        problem = rotation_problem(o["R"], ROTATION_TOLERANCE)
        if problem:
            problems.append(f"{frame} #{object_id}: R {problem}")
    rows = []
    for g in truth:
        key = (g["frame"], g["object_id"])
        o = predicted.get(key)
        if o is None:
            problems.append(f"{g['frame']} #{g['object_id']} ({g['category']}): no estimate")
            continue
        values = np.concatenate([np.ravel(o["R"]), o["t"], o["size"]])
        if not np.isfinite(values).all() or rotation_problem(o["R"], ROTATION_TOLERANCE):
            continue  # reported above
        symmetry = metrics.symmetry_of(g["category"])
        row = {
            "frame": g["frame"], "object_id": g["object_id"], "category": g["category"],
            "rotation_deg": metrics.rotation_error_deg(g["R"], o["R"], symmetry),
            "translation_cm": metrics.translation_error_cm(g["t"], o["t"]),
            "iou": metrics.iou_3d(metrics.Box.make(g["R"], g["t"], g["size"]),
                                  metrics.Box.make(o["R"], o["t"], o["size"]), symmetry),
        }
        rows.append(row)
        if not row["translation_cm"] <= MAX_TRANSLATION_CM:
            problems.append(f"{g['frame']} #{g['object_id']}: translation error {row['translation_cm']:.1f} cm "
                            f"> {MAX_TRANSLATION_CM} cm")
    if rows:
        median = float(np.median([r["rotation_deg"] for r in rows]))
        if not median <= MAX_MEDIAN_ROTATION_DEG:
            problems.append(f"median rotation error {median:.1f} deg > {MAX_MEDIAN_ROTATION_DEG} deg")
    return rows, problems


def _table(rows: list[dict[str, Any]]) -> str:
    out = [f"{'frame':<28} {'id':>4} {'category':<10} {'rot (deg)':>9} {'trans (cm)':>10} {'3D IoU':>7}"]
    out += [f"{r['frame']:<28} {r['object_id']:>4} {r['category']:<10} {r['rotation_deg']:>9.1f} "
            f"{r['translation_cm']:>10.2f} {r['iou']:>7.3f}" for r in rows]
    return "\n".join(out)


def run_check(args: argparse.Namespace) -> int:
    """Run ``check``: 0 when every verification passes, 1 when one fails, 2 when it cannot run."""
    from ..batch.options import PredictOptions
    from ..batch.output import read_lines
    from ..batch.run import run_predict
    from ..evaluation.dataset import ground_truth

    try:
        dataset = args.example if args.example is not None else bundled_example()
        _, truth = ground_truth(dataset)
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"checking on {dataset}")
    with tempfile.TemporaryDirectory(prefix="transnet-check-") as tmp:
        opts = PredictOptions(input=dataset, out=Path(tmp), models=args.models, providers=args.providers,
                              threads=args.threads, num_points=args.num_points, seed=args.seed,
                              upright_within=args.upright_within,
                              precision=args.precision, backend=args.backend, overwrite=True)
        status = run_predict(opts)
        if status not in (EXIT_OK, EXIT_FAILED):
            return EXIT_USAGE if status == EXIT_USAGE else status
        lines, _ = read_lines(Path(tmp) / "predictions.jsonl")
    rows, problems = verify(lines, truth)
    print(_table(rows))
    if rows:
        mean = {k: sum(r[k] for r in rows) / len(rows) for k in ("rotation_deg", "translation_cm", "iou")}
        print(f"mean over {len(rows)} instances: rotation {mean['rotation_deg']:.1f} deg, translation "
              f"{mean['translation_cm']:.2f} cm, 3D IoU {mean['iou']:.3f}")
    print(f"bounds: translation <= {MAX_TRANSLATION_CM} cm per instance, median rotation <= "
          f"{MAX_MEDIAN_ROTATION_DEG} deg, proper rotations (tolerance {ROTATION_TOLERANCE:g})")
    for p in problems:
        print(f"FAIL: {p}")
    if not truth:
        print("FAIL: the example has no visible annotated instance")
    ok = not problems and bool(rows)
    print("check passed" if ok else "check FAILED")
    return EXIT_OK if ok else EXIT_FAILED
