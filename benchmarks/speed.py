"""Speed of ``Estimator.estimate`` and of its parts, against the same weights in torch eager.

    python benchmarks/speed.py [--repeats 20] [--threads N] [--models DIR] [--precision fp32|int8]
        [--checkpoint-stage1 S1 --checkpoint-stage2 S2] [--memory-frames 1000] [--json OUT]

Frames: the first frame of examples/synthetic_scene (640 x 480 RGB and raw depth) with 1, 3 and
6 instance masks synthesised on it (discs of 40 px radius on a 3 x 2 grid, categories in SPEC
order). Stage cost does not depend on a mask's shape (each patch is resampled to P x P).

Weights: the torch nets come from the checkpoints or, without them, are freshly seeded
(``--seed``, default widths); they are exported with ``export.to_onnx.export_models`` to a temporary
model folder, which the ONNX pipeline runs, so both pipelines run identical weights. With
``--models DIR`` the ONNX pipeline runs DIR instead; the torch column then needs the checkpoints DIR
was exported from (their parity with DIR is checked on the first frame). ``--precision int8``
without ``--models`` quantises the temporary folder (export/quantize.py, calibrated on the example
scene: a speed measurement, not an accuracy one).

The torch pipeline is the Estimator itself with its two graph calls answered by the torch modules
(eval mode, ``torch.no_grad``, ``torch.set_num_threads`` = the ONNX threads): cropping, normalisation,
sampling and rotation recovery are the same numpy code. ONNX and torch calls alternate, so both see
the same machine load; the ratio is taken within the run. With ``--precision int8`` an fp32 ONNX
pipeline on the same folder alternates with them too, for the int8 stage-1 speed-up.

Reported: median, quartiles and min/max of the whole call and of each part (FrameEstimate.timings);
the process's peak RSS during each pipeline's calls (VmHWM, reset before each call); multiply-adds
of each stage counted from the ONNX graphs (Conv, MatMul, Gemm; shapes from ONNX shape inference)
and the rate reached, as a fraction of what onnxruntime and numpy reach on a 2048 x 2048 matrix
product here; ``import transnet_infer`` and ``Estimator()`` times; ``transnet-infer predict``
frames/s at 1 and 2 workers; and, with ``--memory-frames``, RSS over that many consecutive frames
in a process without torch.

``--pin-malloc`` fixes glibc malloc's mmap and trim thresholds (``mallopt``) before the pipelines
are built. By default glibc returns large freed blocks to the OS and adapts the thresholds as it
goes, so a pipeline that allocates and frees tens of MB a call (torch eager's attention maps) may
fault those pages in again on every call, depending on the process's allocation history; the
torch column then moves by a quarter between otherwise equal runs (docs/PERFORMANCE.md).
onnxruntime allocates from its own arena and is not affected.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import ctypes
import ctypes.util
import importlib.metadata
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from transnet_infer.models import ModelSet, load_manifest  # noqa: E402

EXAMPLE = REPO / "examples" / "synthetic_scene"
INSTANCE_COUNTS = (1, 3, 6)
DISC_RADIUS_PX = 40
PARTS = ("crop", "stage1", "points", "stage2", "rotation", "total")
PEAK_N = 2048
WARMUP = 2
# Torch against ONNX on the first frame: both compute in float32, in different orders.
PARITY_ATOL = 1e-3
# Calibration patches of an int8 graph made for timing only.
INT8_PATCHES = 12  # every instance of the example scene
# mallopt parameters (glibc malloc.h: name -> (number, value --pin-malloc gives it)): blocks up to
# 32 MiB (glibc's largest mmap threshold) come from the heap, and freed heap is kept up to 1 GiB.
PINNED_MALLOC = {"M_TRIM_THRESHOLD": (-1, 1 << 30), "M_MMAP_THRESHOLD": (-3, 32 << 20)}


# ---------------------------------------------------------------- frames and statistics


@dataclass(frozen=True)
class BenchFrame:
    """One benchmark frame: image, depth (m), intrinsics, label image and its categories."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    label: np.ndarray
    categories: dict[int, str]


def disc_label(shape: tuple[int, int], n: int, radius: float = DISC_RADIUS_PX) -> np.ndarray:
    """Label image with ``n`` (<= 6) discs, ids 1..n, centred on a 3 x 2 grid over the image."""
    h, w = shape
    centres = [((c + 0.5) * w / 3, (r + 0.5) * h / 2) for r in range(2) for c in range(3)]
    if not 1 <= n <= len(centres):
        raise ValueError(f"n must be 1..{len(centres)}, got {n}")
    v, u = np.mgrid[:h, :w]
    label = np.zeros(shape, np.int32)
    for i, (uc, vc) in enumerate(centres[:n]):
        label[(u - uc) ** 2 + (v - vc) ** 2 <= radius**2] = i + 1
    return label


def bench_frames(counts: Sequence[int] = INSTANCE_COUNTS) -> dict[int, BenchFrame]:
    """The example scene's first frame with ``n`` synthesised instances, for each n in counts."""
    from transnet_infer.categories import CATEGORIES
    from transnet_infer.io import ClearPoseDataset

    dataset = ClearPoseDataset(EXAMPLE, load_true=False)
    frame = dataset.load(dataset.refs()[0])
    names = [c.name for c in CATEGORIES]
    return {
        n: BenchFrame(frame.rgb, frame.depth, frame.K, disc_label(frame.depth.shape, n),
                      {i + 1: names[i % len(names)] for i in range(n)})
        for n in counts
    }


def summary(values: Sequence[float]) -> dict[str, float]:
    """Median, quartiles, min and max of a sample."""
    q1, med, q3 = np.percentile(values, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(min(values)),
            "max": float(max(values)), "n": len(values)}


# ---------------------------------------------------------------- memory


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def rss_mib() -> float:
    """Current resident set size (MiB)."""
    return _status_kib("VmRSS") / 1024


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS; False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def peak_rss_mib() -> float:
    """Peak resident set size since the last reset (or since start), MiB."""
    return _status_kib("VmHWM") / 1024


# ---------------------------------------------------------------- the torch pipeline


class TorchModels:
    """Answers an Estimator's graph calls with torch modules in eval mode under ``torch.no_grad``.

    It has the interface the Estimator uses of a ModelSet (``manifest``, ``providers``,
    ``model_dir``, ``precision``, ``run``), so everything around the nets stays the same code.
    """

    def __init__(self, onnx_models: ModelSet, stage1, stage2):
        import torch

        from export.nets import STAGE1_OUTPUTS, STAGE2_OUTPUTS

        self._torch = torch
        self.manifest, self.model_dir = onnx_models.manifest, onnx_models.model_dir
        self.providers, self.precision = ("torch-eager",), "fp32"
        self._nets = {"stage1": (stage1.eval(), STAGE1_OUTPUTS), "stage2": (stage2.eval(), STAGE2_OUTPUTS)}

    def run(self, stage: str, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        net, names = self._nets[stage]
        order = ("rgb", "depth") if stage == "stage1" else ("points", "xyz", "category")
        n = len(feeds[order[0]])
        parts = []
        with self._torch.no_grad():
            for s in range(0, n, chunk):
                args = [self._torch.from_numpy(np.ascontiguousarray(feeds[k][s : s + chunk], np.float32))
                        for k in order]
                parts.append([o.numpy() for o in net(*args)])
        return {name: np.concatenate([p[i] for p in parts]) for i, name in enumerate(names)}


def torch_estimator(onnx_estimator, stage1, stage2):
    """A copy of an Estimator whose two graph calls run the torch modules instead."""
    est = copy.copy(onnx_estimator)
    # Only the graph calls change; validation, crop, sampling and rotation are the Estimator's own code.
    est._models = TorchModels(onnx_estimator._models, stage1, stage2)
    return est


def torch_nets(args: argparse.Namespace):
    """(stage1, stage2, provenance) from the checkpoints, or freshly seeded default nets."""
    import torch

    from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net
    from export.to_onnx import load_checkpoint

    if args.checkpoint_stage1 is not None:
        s1, _ = load_checkpoint(args.checkpoint_stage1, "stage1")
        s2, _ = load_checkpoint(args.checkpoint_stage2, "stage2")
        data = f"checkpoints {args.checkpoint_stage1}, {args.checkpoint_stage2}"
        return s1, s2, {"trained": True, "data_seed": None, "data": data, "command": "benchmarks/speed.py"}
    torch.manual_seed(args.seed)
    return (Stage1Net(DepthNet(), NormalNet()), PointformerNet(),
            {"trained": False, "data_seed": None, "init_seed": args.seed,
             "data": "none (untrained, benchmark)", "command": "benchmarks/speed.py"})


def export_temp_models(out: Path, stage1, stage2, provenance, reference: Path) -> Path:
    """Export the nets to ``out`` with the reference folder's runtime constants and mean sizes."""
    from export.to_onnx import export_models

    m = load_manifest(reference)
    export_models(out, stage1, stage2, patch_size=m.patch_size, num_points=m.num_points,
                  mean_sizes={c.name: list(c.mean_size) for c in m.categories}, provenance=provenance,
                  crop_scale=m.crop_scale, min_crop_px=m.min_crop_px, rgb_mean=m.rgb_mean, rgb_std=m.rgb_std,
                  depth_norm=m.raw["depth_norm"])
    return out


def check_parity(onnx_est, torch_est, frame: BenchFrame) -> float:
    """Largest difference of t, R and size between the two pipelines on a frame; raises if too large."""
    a = onnx_est.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
    b = torch_est.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
    diff = max(float(np.max(np.abs(np.concatenate([x.t - y.t, (x.R - y.R).ravel(), x.size - y.size]))))
               for x, y in zip(a.instances, b.instances, strict=True))
    if diff > PARITY_ATOL:
        raise SystemExit(f"error: torch and ONNX disagree by {diff:.2g} on the first frame: the checkpoints are "
                         f"not the weights of {onnx_est.model_dir}")
    return diff


def pin_malloc() -> dict[str, int]:
    """Fix glibc's malloc thresholds in this process (``--pin-malloc``); returns what was set."""
    name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(name) if name else None
    if libc is None or not hasattr(libc, "mallopt"):
        raise SystemExit("error: --pin-malloc needs glibc's mallopt, which this C library lacks")
    for param, (number, value) in PINNED_MALLOC.items():
        if libc.mallopt(number, value) != 1:
            raise SystemExit(f"error: mallopt({param}, {value}) was refused")
    return {param: value for param, (_, value) in PINNED_MALLOC.items()}


# ---------------------------------------------------------------- timing the pipelines


def time_frames(pipelines: Mapping[str, object], frames: Mapping[int, BenchFrame], repeats: int) -> dict:
    """Per frame and pipeline: timings of every part, and peak RSS during the calls.

    The pipelines' calls alternate within each repeat, so that load on the machine hits them alike.
    """
    results = {}
    peak_ok = reset_peak_rss()
    for n, f in frames.items():
        samples = {name: {p: [] for p in PARTS} for name in pipelines}
        peaks = {name: [] for name in pipelines}
        growth = {name: [] for name in pipelines}
        for r in range(WARMUP + repeats):
            for name, est in pipelines.items():
                before = rss_mib()
                reset_peak_rss()
                res = est.estimate(f.rgb, f.depth, f.K, f.label, f.categories)
                if r < WARMUP:
                    continue
                for p in PARTS:
                    samples[name][p].append(res.timings[p])
                peaks[name].append(peak_rss_mib())
                growth[name].append(peaks[name][-1] - before)
        results[n] = {
            name: {"parts": {p: summary(v) for p, v in samples[name].items()},
                   "peak_rss_mib": max(peaks[name]), "peak_rss_per_call_mib": max(growth[name]),
                   "peak_rss_reset": peak_ok, "samples_total_s": samples[name]["total"]}
            for name in pipelines
        }
    return results


# ---------------------------------------------------------------- multiply-adds and the machine's rate


def _shape(info) -> list[int] | None:
    dims = info.type.tensor_type.shape.dim
    if not info.type.tensor_type.HasField("shape") or any(not d.HasField("dim_value") for d in dims):
        return None
    return [d.dim_value for d in dims]


def count_macs(path: Path, fixed: Mapping[str, Mapping[int, int]]) -> dict[str, int]:
    """Multiply-adds of one run of a graph, per op type (Conv, MatMul, Gemm).

    Dynamic input axes are fixed first (``fixed``: input name -> {axis: size}); shapes of every
    tensor then come from ONNX shape inference with data propagation.

    Raises
    ------
    ValueError
        If the shape of a counted node's operand cannot be inferred (the count would be short).
    """
    import onnx

    model = onnx.load(str(path))
    for inp in model.graph.input:
        for axis, size in fixed.get(inp.name, {}).items():
            dim = inp.type.tensor_type.shape.dim[axis]
            dim.Clear()
            dim.dim_value = size
    model = onnx.shape_inference.infer_shapes(model, data_prop=True)
    shapes = {v.name: _shape(v) for v in (*model.graph.value_info, *model.graph.input, *model.graph.output)}
    shapes.update({t.name: list(t.dims) for t in model.graph.initializer})
    macs = {"Conv": 0, "MatMul": 0, "Gemm": 0}
    for node in model.graph.node:
        if node.op_type not in macs:
            continue
        a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
        out = shapes.get(node.output[0])
        if a is None or b is None or out is None:
            raise ValueError(f"{path.name}: no inferred shape for an operand of {node.op_type} node {node.name!r}")
        if node.op_type == "Conv":
            # Every output element: (C_in / groups) * kH * kW multiply-adds; the weight is (C_out, C_in/g, kH, kW).
            macs["Conv"] += int(np.prod(out)) * int(np.prod(b[1:]))
        elif node.op_type == "MatMul":
            k = a[-1]
            macs["MatMul"] += int(np.prod(out)) * k
        else:
            trans_a = next((at.i for at in node.attribute if at.name == "transA"), 0)
            macs["Gemm"] += int(np.prod(out)) * (a[0] if trans_a else a[1])
    return macs


def stage_macs(folder: Path) -> dict[str, int]:
    """Multiply-adds per instance of each stage, counted on the folder's fp32 graphs (B = 1, N = num_points)."""
    m = load_manifest(folder)
    n = m.num_points
    stage2_axes = {"points": {0: 1, 1: n}, "xyz": {0: 1, 1: n}, "category": {0: 1}}
    return {"stage1": sum(count_macs(folder / m.stage1.file, {"rgb": {0: 1}, "depth": {0: 1}}).values()),
            "stage2": sum(count_macs(folder / m.stage2.file, stage2_axes).values())}


def matmul_rate_onnx(n: int, threads: int, int8: bool = False, runs: int = 5) -> float:
    """GMAC/s onnxruntime reaches on one (n x n) @ (n x n) product (MatMul, or MatMulInteger u8 x s8)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    rng = np.random.default_rng(0)
    if int8:
        a = rng.integers(0, 255, (n, n), dtype=np.uint8)
        b = rng.integers(-127, 127, (n, n), dtype=np.int8)
        node = helper.make_node("MatMulInteger", ["A", "B"], ["C"])
        types = (TensorProto.UINT8, TensorProto.INT8, TensorProto.INT32)
    else:
        a, b = (rng.standard_normal((n, n), dtype=np.float32) for _ in range(2))
        node = helper.make_node("MatMul", ["A", "B"], ["C"])
        types = (TensorProto.FLOAT,) * 3
    graph = helper.make_graph(
        [node], "peak", [helper.make_tensor_value_info("A", types[0], [n, n])],
        [helper.make_tensor_value_info("C", types[2], [n, n])],
        initializer=[onnx.numpy_helper.from_array(b, "B")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    sess.run(None, {"A": a})
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        sess.run(None, {"A": a})
        times.append(time.perf_counter() - t)
    return n**3 / min(times) / 1e9


def matmul_rate_numpy(n: int, runs: int = 5) -> float:
    """GMAC/s numpy (its BLAS, its own threads) reaches on one float32 (n x n) @ (n x n) product."""
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((n, n), dtype=np.float32) for _ in range(2))
    a @ b
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return n**3 / min(times) / 1e9


# ---------------------------------------------------------------- startup, batch, soak


def import_times(runs: int = 5) -> dict[str, dict[str, float]]:
    """``import transnet_infer`` and ``from transnet_infer import Estimator`` in fresh interpreters (s)."""
    out = {}
    for label, stmt in (("import transnet_infer", "import transnet_infer"),
                        ("import transnet_infer.estimator", "import transnet_infer.estimator")):
        code = f"import time; t = time.perf_counter(); {stmt}; print(time.perf_counter() - t)"
        values = [float(subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, capture_output=True,
                                       text=True).stdout) for _ in range(runs)]
        out[label] = summary(values)
    return out


def construct_times(make: Callable[[], object], runs: int = 3) -> dict[str, float]:
    """Seconds to build an Estimator (manifest, hashes, sessions), in this warm process."""
    values = []
    for _ in range(runs):
        t = time.perf_counter()
        make()
        values.append(time.perf_counter() - t)
    return summary(values)


def batch_root(root: Path, scenes: int) -> Path:
    """A ClearPose-layout root of ``scenes`` links to the example scene (3 frames each)."""
    root.mkdir(parents=True)
    for name in ("objects.csv", "model"):
        (root / name).symlink_to(EXAMPLE / name)
    scene = next((EXAMPLE / "test").iterdir())
    for i in range(scenes):
        (root / "test" / f"scene_{i:05d}").parent.mkdir(exist_ok=True)
        (root / "test" / f"scene_{i:05d}").symlink_to(scene, target_is_directory=True)
    return root


def predict_configs(threads: int) -> list[tuple[int, int]]:
    """(workers, threads per worker) to run: one worker at 1 thread and at all of them, and the
    cores split among two workers (the 2-worker speed-up is over the 1-thread single worker)."""
    configs = [(1, 1), (1, threads), (2, max(1, threads // 2))]
    return list(dict.fromkeys(configs))


def predict_rates(models: Path, precision: str, scenes: int, configs: Sequence[tuple[int, int]],
                  tmp: Path) -> dict[str, dict[str, float]]:
    """``transnet-infer predict`` frames/s for each (workers, threads): its own summary and the wall clock."""
    root = batch_root(tmp / "batch", scenes)
    out = {}
    for w, t in configs:
        cmd = [sys.executable, "-m", "transnet_infer.cli", "predict", str(root), "-o", str(tmp / f"out{w}x{t}"),
               "--models", str(models), "--precision", precision, "--workers", str(w), "--threads", str(t),
               "--overwrite", "--no-progress"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - start
        match = re.search(r"(\d+) frames in [\d.]+ s \(([\d.]+) frames/s\)", proc.stdout)
        if proc.returncode != 0 or match is None:
            raise SystemExit(f"error: predict --workers {w} --threads {t} failed ({proc.returncode}): "
                             f"{proc.stderr[-2000:]}")
        frames = int(match.group(1))
        out[f"{w}x{t}"] = {"workers": w, "threads": t, "frames": frames, "frames_per_s": float(match.group(2)),
                           "wall_s": wall, "frames_per_s_with_startup": frames / wall}
    return out


def soak(models: str, precision: str, threads: int | None, frames: int) -> dict:
    """RSS over ``frames`` consecutive estimates with 1..6 instances, in this (torch-free) process."""
    from transnet_infer.estimator import Estimator

    est = Estimator(models, threads=threads, precision=precision)
    by_count = bench_frames(range(1, 7))
    rss = []
    for i in range(frames):
        f = by_count[1 + i % len(by_count)]
        est.estimate(f.rgb, f.depth, f.K, f.label, f.categories)
        rss.append(rss_mib())
    # Warm-up: onnxruntime's arena grows until it has seen the largest batch, so at least two
    # cycles of every instance count, and a tenth of the run.
    warm = min(frames, max(2 * len(by_count), frames // 10))
    base = rss[warm - 1]
    return {"frames": frames, "warmup_frames": warm, "rss_after_warmup_mib": base, "rss_end_mib": rss[-1],
            "rss_max_mib": max(rss), "growth_after_warmup_percent": 100 * (rss[-1] - base) / base,
            "rss_every_100": rss[::100]}


def soak_in_child(models: Path, precision: str, threads: int | None, frames: int) -> dict:
    """:func:`soak` in a fresh interpreter that never imports torch."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--soak-child", "--no-torch", "--models", str(models),
           "--precision", precision, "--memory-frames", str(frames)]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: memory run failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


# ---------------------------------------------------------------- machine and report


def machine() -> dict[str, object]:
    """CPU model, cores, load and library versions."""
    import cv2
    import onnxruntime

    cpu = "unknown"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    info = {"cpu": cpu, "cores_usable": len(os.sched_getaffinity(0)), "cores_total": os.cpu_count(),
            "load_average": os.getloadavg(), "python": platform.python_version(), "numpy": np.__version__,
            "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__, "platform": platform.platform()}
    # The installed version, read without importing torch (which would add to the measured RSS).
    with contextlib.suppress(importlib.metadata.PackageNotFoundError):
        info["torch"] = importlib.metadata.version("torch")
    return info


def _ms(s: Mapping[str, float]) -> str:
    ms = {k: 1e3 * v for k, v in s.items() if k != "n"}
    return f"{ms['median']:8.1f} [{ms['q1']:.1f}-{ms['q3']:.1f}] ({ms['min']:.1f}-{ms['max']:.1f})"


def report(r: Mapping) -> str:
    """The printed tables."""
    lines = [f"machine: {r['machine']}", f"models: {r['models']} precision {r['precision']}, threads {r['threads']}, "
             f"repeats {r['repeats']}", f"malloc thresholds: {r['pinned_malloc'] or 'glibc defaults'}", "",
             "time per call, ms: median [quartiles] (min-max)"]
    for n, per in r["frames"].items():
        for name, res in per.items():
            lines.append(f"{n} instance(s), {name}:")
            lines += [f"  {p:<9}{_ms(res['parts'][p])}" for p in PARTS]
            lines.append(f"  peak RSS {res['peak_rss_mib']:.0f} MiB "
                         f"({round(res['peak_rss_per_call_mib']):+d} MiB within a call)")
        if "torch_over_onnx" in r:
            lines.append(f"  torch / onnx, median total: {r['torch_over_onnx'][n]:.2f}")
        if "torch_over_onnx_fp32" in r:
            lines.append(f"  torch / onnx-fp32, median total: {r['torch_over_onnx_fp32'][n]:.2f}")
        if "int8_stage1_speedup" in r:
            lines.append(f"  stage 1 onnx-fp32 / onnx int8, medians: {r['int8_stage1_speedup'][n]:.2f}")
    peak = r["peak_gmac_s"]
    lines += ["", "rate on a 2048 x 2048 matrix product, GMAC/s: "
              + ", ".join(f"{k} {v:.1f}" for k, v in peak.items())]
    lines.append("stage cost and achieved rate (ONNX pipeline, part time includes its numpy pre/post-processing):")
    for n, stages in r["achieved"].items():
        for stage, a in stages.items():
            lines.append(f"  {n} inst. {stage}: {a['gmac']:.2f} GMAC in {1e3 * a['seconds']:.1f} ms = "
                         f"{a['gmac_s']:.1f} GMAC/s = {100 * a['fraction_of_peak']:.0f} % of {a['peak']}")
    if "import_s" in r:
        lines.append("")
        lines += [f"{k}: {_ms(v)} ms (fresh interpreter)" for k, v in r["import_s"].items()]
        lines.append(f"Estimator(): {_ms(r['construct_s'])} ms")
    rates = r.get("predict", {})
    for b in rates.values():
        lines.append(f"predict --workers {b['workers']} --threads {b['threads']}: {b['frames_per_s']:.2f} frames/s "
                     f"({b['frames']} frames; {b['frames_per_s_with_startup']:.2f} with process start-up)")
    if "1x1" in rates and any(b["workers"] == 2 for b in rates.values()):
        two = next(b for b in rates.values() if b["workers"] == 2)
        lines.append(f"  2 workers / 1 worker at 1 thread: {two['frames_per_s'] / rates['1x1']['frames_per_s']:.2f}")
    if "memory" in r:
        m = r["memory"]
        lines.append(f"memory over {m['frames']} frames (no torch): {m['rss_after_warmup_mib']:.0f} MiB after "
                     f"{m['warmup_frames']} frames, {m['rss_end_mib']:.0f} MiB at the end "
                     f"({m['growth_after_warmup_percent']:+.1f} %), max {m['rss_max_mib']:.0f} MiB")
    return "\n".join(lines)


def achieved(frames_result: Mapping, macs: Mapping[str, int], peak: Mapping[str, float], precision: str) -> dict:
    """Each stage's GMAC/s over its median part time, as a fraction of the matching peak rate."""
    key = "onnxruntime int8" if precision == "int8" else "onnxruntime fp32"
    out = {}
    for n, per in frames_result.items():
        onnx_res = per["onnx"]["parts"]
        out[n] = {}
        for stage in ("stage1", "stage2"):
            gmac = macs[stage] * n / 1e9
            seconds = onnx_res[stage]["median"]
            peak_key = key if stage == "stage1" else "onnxruntime fp32"
            out[n][stage] = {"gmac": gmac, "seconds": seconds, "gmac_s": gmac / seconds, "peak": peak_key,
                             "fraction_of_peak": gmac / seconds / peak[peak_key]}
    return out


# ---------------------------------------------------------------- main


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=20, help="timed calls per frame and pipeline (default 20)")
    p.add_argument("--threads", type=int, help="threads of onnxruntime and torch (default: the usable cores)")
    p.add_argument("--models", type=Path, help="model folder of the ONNX pipeline (default: the torch nets, exported)")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32")
    p.add_argument("--checkpoint-stage1", type=Path)
    p.add_argument("--checkpoint-stage2", type=Path)
    p.add_argument("--seed", type=int, default=0, help="initialisation seed of the nets without checkpoints")
    p.add_argument("--no-torch", action="store_true", help="skip the torch pipeline")
    p.add_argument("--pin-malloc", action="store_true",
                   help="fix glibc malloc's mmap/trim thresholds first (steadier torch timings; see above)")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: startup, predict")
    p.add_argument("--predict-scenes", type=int, default=4, help="example scenes (3 frames each) for predict")
    p.add_argument("--memory-frames", type=int, default=0, help="also measure RSS over this many frames (e.g. 1000)")
    p.add_argument("--json", type=Path, help="also write every number (and the raw samples) here")
    p.add_argument("--soak-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if (args.checkpoint_stage1 is None) != (args.checkpoint_stage2 is None):
        p.error("give both --checkpoint-stage1 and --checkpoint-stage2, or neither")
    if args.models is not None and args.checkpoint_stage1 is None and not args.no_torch:
        p.error("--models without checkpoints: the torch pipeline needs the weights of those graphs "
                "(give --checkpoint-stage1/2, or --no-torch)")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    return args


def _model_folder(args: argparse.Namespace, tmp: Path) -> tuple[Path, object, object]:
    """(ONNX model folder, torch stage 1, torch stage 2); the nets are None with --no-torch and --models."""
    from transnet_infer.models import default_model_dir

    if args.models is not None and args.no_torch:
        return args.models, None, None
    s1, s2, provenance = torch_nets(args)
    if args.models is not None:
        return args.models, s1, s2
    folder = export_temp_models(tmp / "models", s1, s2, provenance, default_model_dir())
    if args.precision == "int8":
        from export.quantize import add_int8_graph, calibration_feeds

        feeds = calibration_feeds(EXAMPLE, folder, INT8_PATCHES, threads=args.threads)
        add_int8_graph(folder, feeds, {"data": str(EXAMPLE), "patches": INT8_PATCHES, "command": "benchmarks/speed.py"})
    return folder, s1, s2


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    if args.soak_child:
        print(json.dumps(soak(str(args.models), args.precision, args.threads, args.memory_frames)))
        return 0
    malloc = pin_malloc() if args.pin_malloc else None
    from transnet_infer.estimator import Estimator

    threads = args.threads or len(os.sched_getaffinity(0))
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    tmp = Path(tempfile.mkdtemp(prefix="transnet-speed-"))
    try:
        folder, s1, s2 = _model_folder(args, tmp)
        onnx_est = Estimator(folder, threads=threads, precision=args.precision)
        pipelines = {"onnx": onnx_est}
        frames = bench_frames()
        result = {"machine": machine(), "models": str(folder), "precision": args.precision, "threads": threads,
                  "repeats": args.repeats, "pinned_malloc": malloc}
        if s1 is not None:
            import torch

            torch.set_num_threads(threads)
            pipelines["torch"] = torch_estimator(onnx_est, s1, s2)
            if args.precision == "fp32":
                result["parity_max_abs"] = check_parity(onnx_est, pipelines["torch"], frames[max(frames)])
        if args.precision == "int8":
            # The keep-or-drop criterion is int8 against fp32 stage 1: measured alternating, in this run.
            pipelines["onnx-fp32"] = Estimator(folder, threads=threads)
        result["frames"] = time_frames(pipelines, frames, args.repeats)
        if "onnx-fp32" in pipelines:
            result["int8_stage1_speedup"] = {
                n: per["onnx-fp32"]["parts"]["stage1"]["median"] / per["onnx"]["parts"]["stage1"]["median"]
                for n, per in result["frames"].items()
            }
        for reference, key in (("onnx", "torch_over_onnx"), ("onnx-fp32", "torch_over_onnx_fp32")):
            if "torch" in pipelines and reference in pipelines:
                result[key] = {
                    n: per["torch"]["parts"]["total"]["median"] / per[reference]["parts"]["total"]["median"]
                    for n, per in result["frames"].items()
                }
        macs = stage_macs(Path(folder))
        result["macs_per_instance"] = macs
        result["peak_gmac_s"] = {"onnxruntime fp32": matmul_rate_onnx(PEAK_N, threads),
                                 "onnxruntime int8": matmul_rate_onnx(PEAK_N, threads, int8=True),
                                 "numpy fp32": matmul_rate_numpy(PEAK_N)}
        result["achieved"] = achieved(result["frames"], macs, result["peak_gmac_s"], args.precision)
        if "startup" not in skip:
            result["import_s"] = import_times()
            result["construct_s"] = construct_times(
                lambda: Estimator(folder, threads=threads, precision=args.precision))
        if "predict" not in skip:
            result["predict"] = predict_rates(Path(folder), args.precision, args.predict_scenes,
                                              predict_configs(threads), tmp)
        if args.memory_frames > 0:
            result["memory"] = soak_in_child(Path(folder), args.precision, threads, args.memory_frames)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(report(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
