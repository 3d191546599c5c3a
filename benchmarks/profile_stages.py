"""Where the time of each graph goes, by operator: onnxruntime's own profiler on the CPU.

    python benchmarks/profile_stages.py [--models DIR] [--instances 6] [--threads 2] [--runs 20]
        [--precision fp32|int8] [--json OUT]

Each stage graph of the folder runs ``--runs`` times on a batch of ``--instances`` random inputs
of the runtime's shapes (stage 1: P x P patches; stage 2: N points), after two warm-up runs, in a
session with profiling on. The table sums the kernel time of every node of the optimised graph
(onnxruntime fuses and re-lays out nodes, so the op types are its own: FusedConv, NchwcConv,
ReorderInput, ...), and sets the multiply-adds counted on the original graph (speed.count_macs)
against the time of the operators that do them, as a rate and as a fraction of the rate the
same session options reach on a 2048 x 2048 matrix product (speed.matmul_rate_onnx).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import speed  # noqa: E402

from transnet_infer.models import default_model_dir, load_manifest  # noqa: E402

# The operators that carry the counted multiply-adds, as onnxruntime names them after fusion.
MAC_OPS = {"Conv", "FusedConv", "NchwcConv", "QLinearConv", "ConvInteger", "MatMul", "FusedMatMul", "Gemm",
           "FusedGemm", "MatMulInteger", "QLinearMatMul", "MatMulIntegerToFloat", "DynamicQuantizeMatMul"}


def random_feeds(stage: str, batch: int, patch: int, points: int, categories: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    if stage == "stage1":
        return {"rgb": rng.standard_normal((batch, 3, patch, patch), dtype=np.float32),
                "depth": rng.uniform(-1, 1, (batch, 1, patch, patch)).astype(np.float32)}
    onehot = np.zeros((batch, categories), np.float32)
    onehot[np.arange(batch), np.arange(batch) % categories] = 1
    return {"points": rng.standard_normal((batch, points, 10), dtype=np.float32),
            "xyz": rng.normal(0, 0.05, (batch, points, 3)).astype(np.float32), "category": onehot}


def profile(path: Path, feeds: dict[str, np.ndarray], threads: int, runs: int) -> dict[str, dict[str, float]]:
    """Kernel microseconds per run, and node count, by onnxruntime op type."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.enable_profiling = True
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for _ in range(2 + runs):
        sess.run(None, feeds)
    trace = Path(sess.end_profiling())
    try:
        events = json.loads(trace.read_text())
    finally:
        trace.unlink(missing_ok=True)
    kernels = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    # The first two runs of every node are the warm-up.
    by_node: dict[str, list[dict]] = defaultdict(list)
    for e in kernels:
        by_node[e["name"]].append(e)
    totals: dict[str, dict[str, float]] = defaultdict(lambda: {"us": 0.0, "nodes": 0})
    for evs in by_node.values():
        op = evs[0]["args"]["op_name"]
        timed = evs[2:]
        totals[op]["us"] += sum(e["dur"] for e in timed) / max(1, len(timed))
        totals[op]["nodes"] += 1
    return dict(totals)


def table(stage: str, totals: dict[str, dict[str, float]], macs: int, peak: float) -> list[str]:
    total_us = sum(v["us"] for v in totals.values())
    mac_us = sum(v["us"] for op, v in totals.items() if op in MAC_OPS)
    lines = [f"{stage}: {total_us / 1e3:.1f} ms of kernels a run, {macs / 1e9:.2f} GMAC",
             f"  {'op type':<24}{'nodes':>6}{'ms':>9}{'share':>8}"]
    for op, v in sorted(totals.items(), key=lambda kv: -kv[1]["us"]):
        lines.append(f"  {op:<24}{v['nodes']:>6}{v['us'] / 1e3:>9.2f}{100 * v['us'] / total_us:>7.1f}%")
    rate = macs / (mac_us * 1e-6) / 1e9
    lines.append(f"  multiply-add operators: {100 * mac_us / total_us:.0f} % of the time, {rate:.1f} GMAC/s = "
                 f"{100 * rate / peak:.0f} % of the {peak:.1f} GMAC/s matrix-product rate; the whole graph: "
                 f"{macs / (total_us * 1e-6) / 1e9:.1f} GMAC/s = {100 * macs / (total_us * 1e-6) / 1e9 / peak:.0f} %")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, default=None, help="model folder (default: the bundled models)")
    p.add_argument("--instances", type=int, default=6, help="batch size of both graphs (default 6)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--runs", type=int, default=20, help="profiled runs after 2 warm-up runs (default 20)")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32", help="stage 1 graph to profile")
    p.add_argument("--json", type=Path, help="also write the numbers here")
    args = p.parse_args(argv)
    if args.instances < 1 or args.runs < 1 or args.threads < 1:
        p.error("--instances, --runs and --threads must be positive")
    folder = args.models or default_model_dir()
    m = load_manifest(folder)
    if args.precision == "int8" and m.stage1_int8 is None:
        p.error(f"{folder} has no stage1_int8 graph (python -m export.quantize adds one)")
    stage1 = m.stage1_int8 if args.precision == "int8" else m.stage1
    macs = speed.stage_macs(Path(folder))
    peak = speed.matmul_rate_onnx(speed.PEAK_N, args.threads, int8=args.precision == "int8")
    peak_fp32 = speed.matmul_rate_onnx(speed.PEAK_N, args.threads) if args.precision == "int8" else peak
    print(f"machine: {speed.machine()}\nmodels: {folder}, {args.instances} instances, {args.threads} threads, "
          f"{args.runs} runs\n")
    result = {"machine": speed.machine(), "models": str(folder), "instances": args.instances,
              "threads": args.threads, "precision": args.precision, "stages": {}}
    for stage, spec, stage_peak in (("stage1", stage1, peak), ("stage2", m.stage2, peak_fp32)):
        feeds = random_feeds(stage, args.instances, m.patch_size, m.num_points, len(m.categories))
        totals = profile(Path(folder) / spec.file, feeds, args.threads, args.runs)
        stage_macs = macs[stage] * args.instances
        print("\n".join(table(stage, totals, stage_macs, stage_peak)) + "\n")
        result["stages"][stage] = {"macs": stage_macs, "peak_gmac_s": stage_peak, "ops": totals}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
