"""Accuracy of each backend and precision against onnxruntime fp32 on a dataset with ground truth.

    python benchmarks/accuracy_backends.py ROOT [--models DIR] [--runtimes LIST] [--threads 2]
        [--calibration CAL] [--patches 64] [--json OUT]

For every runtime (``backend-precision``, default onnxruntime-fp32, openvino-fp32, openvino-bf16):
``predict_dataset`` over ROOT (a ClearPose-layout root, set or scene), then the pose report of
``transnet-infer eval`` (docs/SPEC.md §5.6: the Table-1 metrics, mean over categories), and
stage 1's depth and normal errors in patch space (export/quantize.py ``stage1_metrics``). The
int8 runtimes need a ``stage1_int8`` graph: if the folder has none, a copy gets one calibrated
on ``--calibration`` (default ROOT itself, which flatters int8: say so when quoting it).
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

DEFAULT_RUNTIMES = ("onnxruntime-fp32", "openvino-fp32", "openvino-bf16")
CALIBRATION_PATCHES = 64


def measure(root: Path, models: Path, runtime: str, threads: int, tmp: Path) -> dict:
    """Table-1 metrics (mean over categories, percent) and stage-1 errors of one runtime on ROOT."""
    from export.quantize import stage1_metrics
    from transnet_infer.batch.run import predict_dataset
    from transnet_infer.evaluation.dataset import evaluation

    backend, precision = runtime.split("-")
    out = tmp / runtime
    status = predict_dataset(root, out, models=models, threads=threads, backend=backend, precision=precision,
                             overwrite=True, out_stream=io.StringIO(), err_stream=sys.stderr)
    if status != 0:
        raise SystemExit(f"error: predict with {runtime} ended with status {status}")
    report = evaluation(root, out / "predictions.jsonl")["report"]
    stage1 = stage1_metrics(models, root, precision, threads, backend=backend)
    return {"table1": dict(report.mean), "instances": sum(report.counts.values()), "stage1": stage1}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root", type=Path)
    p.add_argument("--models", type=Path, help="model folder (default: the shipped models)")
    p.add_argument("--runtimes", default=",".join(DEFAULT_RUNTIMES))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--calibration", type=Path, help="frames that calibrate a missing int8 graph (default ROOT)")
    p.add_argument("--patches", type=int, default=CALIBRATION_PATCHES, help="calibration patches (default 64)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    from transnet_infer.models import default_model_dir, load_manifest

    models = args.models or default_model_dir()
    runtimes = [r.strip() for r in args.runtimes.split(",") if r.strip()]
    tmp = Path(tempfile.mkdtemp(prefix="transnet-accuracy-"))
    try:
        folders = {r: models for r in runtimes}
        if any(r.endswith("int8") for r in runtimes) and load_manifest(models).stage1_int8 is None:
            from export.quantize import add_int8_graph, calibration_feeds

            cal = args.calibration or args.root
            folder8 = tmp / "models-int8"
            shutil.copytree(models, folder8)
            feeds = calibration_feeds(cal, folder8, args.patches, threads=args.threads)
            add_int8_graph(folder8, feeds, {"data": cal.name, "patches": args.patches,
                                            "command": "benchmarks/accuracy_backends.py"})
            folders |= {r: folder8 for r in runtimes if r.endswith("int8")}
        results = {r: measure(args.root, folders[r], r, args.threads, tmp) for r in runtimes}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ref = results[runtimes[0]]
    keys = list(ref["table1"])
    print(f"{args.root}: {ref['instances']} instances, {ref['stage1']['patches']} stage-1 patches; "
          f"differences against {runtimes[0]}\n")
    print("| runtime | " + " | ".join(keys) + " | largest change (points) | depth MAE (m) | normals MAE (rad) |")
    print("|---" * (len(keys) + 4) + "|")
    for r, res in results.items():
        cells = [f"{res['table1'][k]:.1f}" for k in keys]
        worst = max(abs(res["table1"][k] - ref["table1"][k]) for k in keys)
        mae, ref_mae = res["stage1"]["depth"]["mae_m"], ref["stage1"]["depth"]["mae_m"]
        change = 100 * (mae - ref_mae) / ref_mae
        print(f"| {r} | " + " | ".join(cells) + f" | {worst:.2f} | {mae:.4f} ({change:+.1f} %) "
              f"| {res['stage1']['normals']['mae_rad']:.4f} |")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
