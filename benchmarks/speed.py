"""Speed of ``Estimator.estimate`` on every backend and precision, against the same weights in torch eager.

    python benchmarks/speed.py [--models DIR] [--threads N] [--repeats 20] [--pipelines LIST]
        [--conditions idle,busy] [--checkpoint-stage1 S1 --checkpoint-stage2 S2] [--memory-frames 1000]
        [--json OUT]

Pipelines, side by side in one run (``--pipelines``, default all): ``onnxruntime-fp32`` (the
default Estimator), ``onnxruntime-int8``, ``openvino-fp32``, ``openvino-bf16``, ``openvino-int8``
(stage 1 from the QDQ graph, stage 2 in bf16), ``torch-fp32`` (eager) and ``torch-bf16`` (eager
under ``torch.autocast("cpu", torch.bfloat16)``). Their calls alternate within each repeat, so
every pipeline sees the same machine load; compare only ratios measured within one run.

Frames: the first frame of examples/synthetic_scene (640 x 480 RGB and raw depth) with 1, 3 and
6 instance masks synthesised on it (discs of 40 px radius on a 3 x 2 grid, categories in SPEC
order). Stage cost does not depend on a mask's shape (each patch is resampled to P x P).

Conditions (``--conditions``): ``idle`` (nothing started by the script) and ``busy`` (one
competing process spinning on a core for the whole measurement).

Weights: ``--models`` (default: the shipped models). The torch nets get the graphs' own weights,
rebuilt from the ONNX initializers (export/nets/from_onnx.py), or from checkpoints if given; their
parity with onnxruntime is checked on the 6-instance frame before anything is timed. The int8
pipelines need a ``stage1_int8`` graph: when the folder has none, a copy of it gets one,
quantised by export/quantize.py on the example scene (12 patches: a speed measurement, not an
accuracy one).

Reported: median, quartiles and min/max of the whole call and of each part (FrameEstimate.timings);
the time inside the two graphs and the time and share of the call outside them (below); ratios
against onnxruntime fp32, OpenVINO bf16 against torch bf16, busy against idle; multiply-adds of
each stage counted from the ONNX graphs (Conv, MatMul, Gemm; shapes from ONNX shape inference)
and the rate reached inside each stage's graph, as a fraction of the machine's matrix-product rate at that stage's
precision (fp32, bf16, int8: the best of onnxruntime, numpy, OpenVINO and torch on a 2048 x 2048
product here); ``import`` and ``Estimator()`` times per pipeline; ``transnet-infer predict``
frames/s; and, with ``--memory-frames``, RSS over that many consecutive frames in a process
without torch, for onnxruntime fp32 and OpenVINO bf16.

Graph time is measured directly: each pipeline's model set is wrapped so that every graph call
(``run``, one per stage, all its chunks) is timed, and the calls of one ``estimate`` are added up
("graphs"). "outside graphs" is, per call, the total less that sum: the Python and NumPy work of
the SDK (input checks, crop, stage-1 input normalisation and its undoing, point sampling and
features, rotation, results). The parts ``stage1`` and ``stage2`` of FrameEstimate.timings
include NumPy work around their graph (normalisation, stacking), so total less those two parts
would understate it.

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
import importlib.util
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

from benchmarks.example_scenes import example_root  # noqa: E402
from transnet_infer.models import load_manifest  # noqa: E402

EXAMPLE = REPO / "examples" / "synthetic_scene"
INSTANCE_COUNTS = (1, 3, 6)
DISC_RADIUS_PX = 40
PARTS = ("crop", "stage1", "points", "stage2", "rotation", "total")
# Measured here, not in FrameEstimate.timings: the seconds inside the graphs, and the rest of the call.
GRAPHS, OUTSIDE, OUTSIDE_SHARE = "graphs", "outside_graphs", "outside_graphs_share"
# The seconds inside each stage's graph alone (the stage parts of FrameEstimate.timings include
# the NumPy work around the call): what the multiply-add rates are computed over.
# The handle graph runs only where the model folder has one (for the container of the 3- and 6-instance
# frames and the tableware of the 6-instance one).
GRAPH_STAGES = {"stage1": "graph_stage1", "stage2": "graph_stage2", "handle": "graph_handle"}
PIPELINES = ("onnxruntime-fp32", "onnxruntime-int8", "openvino-fp32", "openvino-bf16", "openvino-int8",
             "torch-fp32", "torch-bf16")
REFERENCE = "onnxruntime-fp32"
CONDITIONS = ("idle", "busy")
PEAK_N = 2048
WARMUP = 2
# Torch against onnxruntime on the 6-instance frame: both compute in float32, in different orders.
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
    ``bf16`` runs each call under CPU autocast to bfloat16 (outputs cast back to float32).
    """

    def __init__(self, onnx_models, stage1, stage2, bf16: bool):
        import torch

        from export.nets import STAGE1_OUTPUTS, STAGE2_OUTPUTS

        self._torch, self._bf16, self._onnx = torch, bf16, onnx_models
        self.manifest, self.model_dir = onnx_models.manifest, onnx_models.model_dir
        self.providers, self.precision = ("torch-eager",), "bf16" if bf16 else "fp32"
        self.backend, self.device = "torch", "cpu"
        # The small handle graph (no torch net here) stays onnxruntime's, in every pipeline.
        self.stages = {**onnx_models.stages,
                       **{s: {"graph": "torch eager", "precision": self.precision} for s in ("stage1", "stage2")}}
        self._nets = {"stage1": (stage1.eval(), STAGE1_OUTPUTS), "stage2": (stage2.eval(), STAGE2_OUTPUTS)}

    def run(self, stage: str, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        if stage not in self._nets:
            return self._onnx.run(stage, feeds, chunk)
        torch = self._torch
        net, names = self._nets[stage]
        order = ("rgb", "depth") if stage == "stage1" else ("points", "xyz", "category")
        n = len(feeds[order[0]])
        parts = []
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if self._bf16 else contextlib.nullcontext()
        with torch.no_grad(), autocast:
            for s in range(0, n, chunk):
                args = [torch.from_numpy(np.ascontiguousarray(feeds[k][s : s + chunk], np.float32)) for k in order]
                parts.append([o.float().numpy() for o in net(*args)])
        return {name: np.concatenate([p[i] for p in parts]) for i, name in enumerate(names)}


def torch_estimator(onnx_estimator, stage1, stage2, bf16: bool = False):
    """A copy of an Estimator whose two graph calls run the torch modules instead."""
    est = copy.copy(onnx_estimator)
    # Only the graph calls change; validation, crop, sampling and rotation are the Estimator's own code.
    est._models = TorchModels(onnx_estimator._models, stage1, stage2, bf16)
    return est


def torch_nets(args: argparse.Namespace, folder: Path):
    """(stage1, stage2): from the checkpoints if given, else rebuilt from the folder's ONNX initializers."""
    if args.checkpoint_stage1 is not None:
        from export.to_onnx import load_checkpoint

        return tuple(load_checkpoint(path, stage)[0]
                     for path, stage in ((args.checkpoint_stage1, "stage1"), (args.checkpoint_stage2, "stage2")))
    from export.nets.from_onnx import nets_from_onnx

    return nets_from_onnx(folder)


def check_parity(onnx_est, torch_est, frame: BenchFrame) -> float:
    """Largest difference of t, R and size between the two pipelines on a frame; raises if too large."""
    a = onnx_est.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
    b = torch_est.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
    diff = max(float(np.max(np.abs(np.concatenate([x.t - y.t, (x.R - y.R).ravel(), x.size - y.size]))))
               for x, y in zip(a.instances, b.instances, strict=True))
    if diff > PARITY_ATOL:
        raise SystemExit(f"error: torch and ONNX disagree by {diff:.2g} on the first frame: the torch weights are "
                         f"not those of {onnx_est.model_dir}")
    return diff


def int8_folder(folder: Path, tmp: Path, threads: int) -> Path:
    """``folder`` if it has a ``stage1_int8`` graph, else a copy with one quantised on the example scene."""
    if load_manifest(folder).stage1_int8 is not None:
        return folder
    from export.quantize import add_int8_graph, calibration_feeds

    out = tmp / "models-int8"
    shutil.copytree(folder, out)
    feeds = calibration_feeds(EXAMPLE, out, INT8_PATCHES, threads=threads)
    add_int8_graph(out, feeds, {"data": "examples/synthetic_scene", "patches": INT8_PATCHES,
                                "command": "benchmarks/speed.py"})
    return out


def build_pipelines(names: Sequence[str], folder: Path, folder8: Path | None, threads: int, nets) -> dict:
    """name -> Estimator (the torch ones share the onnxruntime fp32 Estimator's numpy code)."""
    from transnet_infer.estimator import Estimator

    out = {}
    base = Estimator(folder, threads=threads)
    for name in names:
        backend, precision = name.split("-")
        if backend == "torch":
            out[name] = torch_estimator(base, *nets, bf16=precision == "bf16")
        elif name == REFERENCE:
            out[name] = base
        else:
            out[name] = Estimator(folder8 if precision == "int8" else folder, threads=threads, backend=backend,
                                  precision=precision)
    for est in out.values():
        est._models = GraphClock(est._models)
    return out


class GraphClock:
    """A pipeline's model set (ModelSet or TorchModels) whose graph calls add up their wall time.

    ``stage_seconds[stage]`` grows by the duration of every ``run`` of that stage (one call, all its
    chunks), ``seconds`` is their sum; the caller calls ``reset`` before an ``estimate`` and reads
    the frame's graph times after it. Every other attribute is the wrapped model set's, so
    the Estimator works unchanged.
    """

    def __init__(self, models):
        self.models = models
        self.reset()

    def reset(self) -> None:
        self.stage_seconds = dict.fromkeys(GRAPH_STAGES, 0.0)

    @property
    def seconds(self) -> float:
        return sum(self.stage_seconds.values())

    def __getattr__(self, name: str):
        # Called only for names the clock lacks; special names stay its own, so that copying or
        # pickling a clock never recurses through a ``models`` not yet set.
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.models, name)

    def run(self, stage: str, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        start = time.perf_counter()
        try:
            return self.models.run(stage, feeds, chunk)
        finally:
            self.stage_seconds[stage] += time.perf_counter() - start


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


@contextlib.contextmanager
def competing_process(on: bool):
    """One process spinning on a core for the duration (``busy``), or nothing (``idle``)."""
    if not on:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it reach the run queue before the first timed call
        yield proc.pid
    finally:
        proc.kill()
        proc.wait()


# ---------------------------------------------------------------- timing the pipelines


def time_frames(pipelines: Mapping[str, object], frames: Mapping[int, BenchFrame], repeats: int) -> dict:
    """Per frame and pipeline: timings of every part, the graphs' time, and peak RSS during the calls.

    The pipelines' calls alternate within each repeat, so that load on the machine hits them alike.
    The pipelines' model sets are :class:`GraphClock` objects (:func:`build_pipelines`); per call,
    ``graphs`` is their time and ``outside_graphs`` the total less it (also as a share of the total).
    """
    results = {}
    peak_ok = reset_peak_rss()
    for n, f in frames.items():
        samples = {name: {p: [] for p in (*PARTS, GRAPHS, OUTSIDE, OUTSIDE_SHARE, *GRAPH_STAGES.values())}
                   for name in pipelines}
        peaks = {name: [] for name in pipelines}
        growth = {name: [] for name in pipelines}
        for r in range(WARMUP + repeats):
            for name, est in pipelines.items():
                before = rss_mib()
                reset_peak_rss()
                est._models.reset()
                res = est.estimate(f.rgb, f.depth, f.K, f.label, f.categories)
                if r < WARMUP:
                    continue
                for p in PARTS:
                    samples[name][p].append(res.timings[p])
                graphs, total = est._models.seconds, res.timings["total"]
                samples[name][GRAPHS].append(graphs)
                samples[name][OUTSIDE].append(total - graphs)
                samples[name][OUTSIDE_SHARE].append((total - graphs) / total)
                for stage, part in GRAPH_STAGES.items():
                    samples[name][part].append(est._models.stage_seconds[stage])
                peaks[name].append(peak_rss_mib())
                growth[name].append(peaks[name][-1] - before)
        results[n] = {
            name: {"parts": {p: summary(v) for p, v in samples[name].items()},
                   "peak_rss_mib": max(peaks[name]), "peak_rss_per_call_mib": max(growth[name]),
                   "peak_rss_reset": peak_ok, "samples_total_s": samples[name]["total"],
                   "samples_graphs_s": samples[name][GRAPHS]}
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


def _matmul_graph(n: int, int8: bool) -> bytes:
    """ONNX graph of one (n x n) @ (n x n) float product; with ``int8`` both operands pass through
    Quantize/DequantizeLinear (int8, symmetric), the QDQ form OpenVINO runs as an int8 product."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    b = rng.standard_normal((n, n), dtype=np.float32)
    scale = np.float32(np.abs(b).max() / 127)
    if int8:
        q = np.clip(np.round(b / scale), -127, 127).astype(np.int8)
        inits = [numpy_helper.from_array(q, "Bq"), numpy_helper.from_array(np.array(scale), "s"),
                 numpy_helper.from_array(np.array(0, np.int8), "z")]
        nodes = [helper.make_node("QuantizeLinear", ["A", "s", "z"], ["Aq"]),
                 helper.make_node("DequantizeLinear", ["Aq", "s", "z"], ["Ad"]),
                 helper.make_node("DequantizeLinear", ["Bq", "s", "z"], ["Bd"]),
                 helper.make_node("MatMul", ["Ad", "Bd"], ["C"])]
    else:
        inits, nodes = [numpy_helper.from_array(b, "B")], [helper.make_node("MatMul", ["A", "B"], ["C"])]
    graph = helper.make_graph(nodes, "peak", [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])], initializer=inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def _best_rate(n: int, call: Callable[[], object], runs: int) -> float:
    call()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        call()
        times.append(time.perf_counter() - t)
    return n**3 / min(times) / 1e9


def matmul_rate_openvino(n: int, threads: int, compute: str, int8: bool = False, runs: int = 5) -> float:
    """GMAC/s OpenVINO's CPU plugin reaches on one (n x n) product: fp32 or bf16 compute, or int8 (QDQ)."""
    import openvino as ov

    core = ov.Core()
    config = {"INFERENCE_PRECISION_HINT": {"fp32": "f32", "bf16": "bf16"}[compute],
              "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": "1"}
    compiled = core.compile_model(core.read_model(model=_matmul_graph(n, int8)), "CPU", config)
    req = compiled.create_infer_request()
    a = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    return _best_rate(n, lambda: req.infer({0: a}), runs)


def matmul_rate_torch_bf16(n: int, threads: int, runs: int = 5) -> float:
    """GMAC/s torch reaches on one bfloat16 (n x n) product (oneDNN; AMX where the CPU has it)."""
    import torch

    torch.set_num_threads(threads)
    a, b = (torch.randn(n, n, dtype=torch.bfloat16) for _ in range(2))
    return _best_rate(n, lambda: a @ b, runs)


def peak_rates(threads: int, openvino: bool, torch: bool) -> dict[str, dict[str, float]]:
    """Matrix-product rates per precision and source; each precision's limit is its best source."""
    rates = {"fp32": {"onnxruntime": matmul_rate_onnx(PEAK_N, threads), "numpy": matmul_rate_numpy(PEAK_N)},
             "bf16": {}, "int8": {"onnxruntime MatMulInteger": matmul_rate_onnx(PEAK_N, threads, int8=True)}}
    if openvino:
        rates["fp32"]["openvino"] = matmul_rate_openvino(PEAK_N, threads, "fp32")
        rates["bf16"]["openvino"] = matmul_rate_openvino(PEAK_N, threads, "bf16")
        rates["int8"]["openvino QDQ"] = matmul_rate_openvino(PEAK_N, threads, "bf16", int8=True)
    if torch:
        rates["bf16"]["torch"] = matmul_rate_torch_bf16(PEAK_N, threads)
    return rates


def limits(rates: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """The machine's matrix-product limit per precision: the best rate measured for it."""
    return {p: max(r.values()) for p, r in rates.items() if r}


# ---------------------------------------------------------------- startup, batch, soak


def import_times(runs: int = 5) -> dict[str, dict[str, float]]:
    """``import transnet_infer``, ``transnet_infer.estimator`` and ``openvino`` in fresh interpreters (s)."""
    out = {}
    for label, stmt in (("import transnet_infer", "import transnet_infer"),
                        ("import transnet_infer.estimator", "import transnet_infer.estimator"),
                        ("import openvino", "import openvino")):
        if label == "import openvino" and importlib.util.find_spec("openvino") is None:
            continue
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


def predict_configs(threads: int) -> list[tuple[int, int]]:
    """(workers, threads per worker) to run: one worker at 1 thread and at all of them, and the
    cores split among two workers (the 2-worker speed-up is over the 1-thread single worker)."""
    configs = [(1, 1), (1, threads), (2, max(1, threads // 2))]
    return list(dict.fromkeys(configs))


def predict_rates(models: Path, pipeline: str, scenes: int, configs: Sequence[tuple[int, int]],
                  tmp: Path) -> dict[str, dict[str, float]]:
    """``transnet-infer predict`` frames/s for each (workers, threads): its own summary and the wall clock."""
    root = example_root(tmp / "batch", scenes)
    out = {}
    for w, t in configs:
        cmd = [sys.executable, "-m", "transnet_infer.cli", "predict", str(root), "-o", str(tmp / f"out{w}x{t}"),
               "--models", str(models), "--backend", pipeline.split("-")[0], "--precision",
               pipeline.split("-")[1], "--workers", str(w), "--threads", str(t),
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


def soak(models: str, pipeline: str, threads: int | None, frames: int) -> dict:
    """RSS over ``frames`` consecutive estimates with 1..6 instances, in this (torch-free) process."""
    from transnet_infer.estimator import Estimator

    backend, precision = pipeline.split("-")
    est = Estimator(models, threads=threads, backend=backend, precision=precision)
    by_count = bench_frames(range(1, 7))
    rss = []
    for i in range(frames):
        f = by_count[1 + i % len(by_count)]
        est.estimate(f.rgb, f.depth, f.K, f.label, f.categories)
        rss.append(rss_mib())
    # Warm-up: the backends' arenas grow until they have seen the largest batch, so at least two
    # cycles of every instance count, and a tenth of the run.
    warm = min(frames, max(2 * len(by_count), frames // 10))
    base = rss[warm - 1]
    return {"frames": frames, "warmup_frames": warm, "rss_after_warmup_mib": base, "rss_end_mib": rss[-1],
            "rss_max_mib": max(rss), "growth_after_warmup_percent": 100 * (rss[-1] - base) / base,
            "rss_every_100": rss[::100]}


def soak_in_child(models: Path, pipeline: str, threads: int | None, frames: int) -> dict:
    """:func:`soak` in a fresh interpreter that never imports torch."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--soak-child", pipeline, "--models", str(models),
           "--memory-frames", str(frames)]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: memory run failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


# ---------------------------------------------------------------- machine and report


def machine() -> dict[str, object]:
    """CPU model and matrix-engine flags, cores, load and library versions."""
    import cv2
    import onnxruntime

    from transnet_infer.backends import cpu_flags

    cpu = "unknown"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    flags = cpu_flags()
    info = {"cpu": cpu, "cpu_flags": None if flags is None else [f for f, on in flags.items() if on],
            "cores_usable": len(os.sched_getaffinity(0)), "cores_total": os.cpu_count(),
            "load_average": os.getloadavg(), "python": platform.python_version(), "numpy": np.__version__,
            "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__, "platform": platform.platform()}
    # Installed versions, read without importing (torch would add to the measured RSS).
    for dist in ("torch", "openvino"):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            info[dist] = importlib.metadata.version(dist)
    return info


def _med(res: Mapping, part: str) -> float:
    return res["parts"][part]["median"]


def ratios(frames: Mapping) -> dict[str, dict]:
    """Per instance count: each pipeline's median total against onnxruntime fp32 (> 1 = faster), and
    OpenVINO bf16 against torch eager bf16."""
    out: dict[str, dict] = {"speedup_over_onnxruntime_fp32": {}, "openvino_bf16_over_torch_bf16": {}}
    for n, per in frames.items():
        if REFERENCE in per:
            ref = _med(per[REFERENCE], "total")
            out["speedup_over_onnxruntime_fp32"][n] = {k: ref / _med(v, "total") for k, v in per.items()}
        if "openvino-bf16" in per and "torch-bf16" in per:
            out["openvino_bf16_over_torch_bf16"][n] = _med(per["torch-bf16"], "total") / _med(per["openvino-bf16"],
                                                                                          "total")
    return out


def achieved(frames: Mapping, macs: Mapping[str, int], limit: Mapping[str, float], stage_precisions: Mapping) -> dict:
    """Each pipeline's GMAC/s per stage over the median time inside that stage's graph, as a
    fraction of the machine's matrix-product limit at the precision that stage computes in."""
    out: dict = {}
    for n, per in frames.items():
        out[n] = {}
        for name, res in per.items():
            out[n][name] = {}
            for stage in ("stage1", "stage2"):
                precision = stage_precisions[name][stage]
                gmac = macs[stage] * n / 1e9
                seconds = _med(res, GRAPH_STAGES[stage])
                rate = gmac / seconds
                out[n][name][stage] = {"gmac": gmac, "seconds": seconds, "gmac_s": rate, "precision": precision,
                                       "fraction_of_limit": rate / limit[precision] if precision in limit else None}
    return out


def _ms(s: Mapping[str, float]) -> str:
    ms = {k: 1e3 * v for k, v in s.items() if k != "n"}
    return f"{ms['median']:.1f} [{ms['q1']:.1f}-{ms['q3']:.1f}]"


def report(r: Mapping) -> str:
    """The printed tables (markdown, as docs/PERFORMANCE.md quotes them)."""
    lines = [f"machine: {r['machine']}", f"models: {r['models']}, threads {r['threads']}, repeats {r['repeats']}, "
             f"malloc thresholds: {r['pinned_malloc'] or 'glibc defaults'}"]
    if "parity_max_abs" in r:
        lines.append(f"torch (weights from the graphs) against onnxruntime fp32: largest difference "
                     f"{r['parity_max_abs']:.2g} in t, R, size")
    for cond, frames in r["frames"].items():
        lines += ["", f"### {cond}: ms, median [quartiles] of {r['repeats']} calls; graphs: the time inside the "
                  "two graphs; outside graphs: the median over calls of total - graphs (and of its share)", "",
                  "| instances | pipeline | crop | stage 1 | points | stage 2 | rotation | graphs | total "
                  "| outside graphs | x onnxruntime fp32 |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        rat = r["ratios"][cond]["speedup_over_onnxruntime_fp32"]
        for n, per in frames.items():
            for name, res in per.items():
                cells = [f"{1e3 * _med(res, p):.1f}" for p in (*PARTS[:-1], GRAPHS)]
                lines.append(f"| {n} | {name} | " + " | ".join(cells) + f" | {_ms(res['parts']['total'])} | "
                             f"{1e3 * _med(res, OUTSIDE):.1f} ({100 * _med(res, OUTSIDE_SHARE):.1f} %) | "
                             f"{rat.get(n, {}).get(name, float('nan')):.2f} |")
        for n, v in r["ratios"][cond]["openvino_bf16_over_torch_bf16"].items():
            lines.append(f"openvino-bf16 against torch-bf16 at {n} instance(s): {v:.2f}x")
    if "busy_over_idle" in r:
        lines += ["", "busy / idle, median total:", ""]
        for n, per in r["busy_over_idle"].items():
            lines.append(f"  {n} instance(s): " + ", ".join(f"{k} {v:.2f}" for k, v in per.items()))
    lines += ["", f"matrix-product rate on {PEAK_N} x {PEAK_N}, GMAC/s (limit = best):"]
    for precision, rates in r["peak_gmac_s"].items():
        lines.append(f"  {precision}: " + ", ".join(f"{k} {v:.1f}" for k, v in rates.items())
                     + (f" -> limit {r['limit_gmac_s'][precision]:.1f}" if precision in r["limit_gmac_s"] else ""))
    lines += ["", "stage rate against the limit of its precision (idle; over the time inside the stage's graph):", "",
              "| instances | pipeline | stage 1 | stage 2 |", "|---|---|---|---|"]
    for n, per in r["achieved"].items():
        for name, st in per.items():
            cells = [f"{a['gmac_s']:.0f} GMAC/s = {100 * a['fraction_of_limit']:.0f} % of {a['precision']}"
                     if a["fraction_of_limit"] is not None else f"{a['gmac_s']:.0f} GMAC/s" for a in st.values()]
            lines.append(f"| {n} | {name} | " + " | ".join(cells) + " |")
    if "import_s" in r:
        lines.append("")
        lines += [f"{k}: {_ms(v)} ms (fresh interpreter)" for k, v in r["import_s"].items()]
        lines += [f"Estimator() {k}: {_ms(v)} ms (warm process)" for k, v in r["construct_s"].items()]
    for pipeline, rates in r.get("predict", {}).items():
        for b in rates.values():
            lines.append(f"predict {pipeline} --workers {b['workers']} --threads {b['threads']}: "
                         f"{b['frames_per_s']:.2f} frames/s ({b['frames']} frames)")
    for pipeline, m in r.get("memory", {}).items():
        lines.append(f"memory {pipeline} over {m['frames']} frames (no torch): {m['rss_after_warmup_mib']:.0f} MiB "
                     f"after {m['warmup_frames']} frames, {m['rss_end_mib']:.0f} MiB at the end "
                     f"({m['growth_after_warmup_percent']:+.1f} %), max {m['rss_max_mib']:.0f} MiB")
    return "\n".join(lines)


# ---------------------------------------------------------------- main


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=20, help="timed calls per frame and pipeline (default 20)")
    p.add_argument("--threads", type=int, help="threads of every backend and of torch (default: the usable cores)")
    p.add_argument("--models", type=Path, help="model folder (default: the shipped models)")
    p.add_argument("--pipelines", default=",".join(PIPELINES), help=f"comma-separated, of {', '.join(PIPELINES)}")
    p.add_argument("--conditions", default=",".join(CONDITIONS), help="idle, busy (one competing busy process)")
    p.add_argument("--checkpoint-stage1", type=Path, help="torch weights from checkpoints instead of the graphs")
    p.add_argument("--checkpoint-stage2", type=Path)
    p.add_argument("--pin-malloc", action="store_true",
                   help="fix glibc malloc's mmap/trim thresholds first (steadier torch timings; see above)")
    p.add_argument("--skip", default="", help="comma-separated parts to skip: startup, predict")
    p.add_argument("--predict-scenes", type=int, default=4, help="example scenes (3 frames each) for predict")
    p.add_argument("--memory-frames", type=int, default=0, help="also measure RSS over this many frames (e.g. 1000)")
    p.add_argument("--json", type=Path, help="also write every number (and the raw samples) here")
    p.add_argument("--soak-child", metavar="PIPELINE", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if (args.checkpoint_stage1 is None) != (args.checkpoint_stage2 is None):
        p.error("give both --checkpoint-stage1 and --checkpoint-stage2, or neither")
    args.pipelines = [x.strip() for x in args.pipelines.split(",") if x.strip()]
    args.conditions = [x.strip() for x in args.conditions.split(",") if x.strip()]
    if unknown := [x for x in args.pipelines if x not in PIPELINES]:
        p.error(f"--pipelines: unknown {unknown}")
    if REFERENCE not in args.pipelines:
        args.pipelines.insert(0, REFERENCE)  # every ratio is against it
    if unknown := [x for x in args.conditions if x not in CONDITIONS]:
        p.error(f"--conditions: unknown {unknown}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    from transnet_infer.models import default_model_dir

    folder = args.models if args.models is not None else default_model_dir()
    if args.soak_child:
        print(json.dumps(soak(str(folder), args.soak_child, args.threads, args.memory_frames)))
        return 0
    malloc = pin_malloc() if args.pin_malloc else None
    from transnet_infer.estimator import Estimator

    threads = args.threads or len(os.sched_getaffinity(0))
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    names = args.pipelines
    tmp = Path(tempfile.mkdtemp(prefix="transnet-speed-"))
    try:
        folder8 = int8_folder(folder, tmp, threads) if any(n.endswith("int8") for n in names) else None
        nets = None
        if any(n.startswith("torch") for n in names):
            import torch

            torch.set_num_threads(threads)
            nets = torch_nets(args, folder)
        pipelines = build_pipelines(names, folder, folder8, threads, nets)
        frames = bench_frames()
        result = {"machine": machine(), "models": str(folder), "threads": threads, "repeats": args.repeats,
                  "pinned_malloc": malloc, "pipelines": {k: v.stages for k, v in pipelines.items()}}
        if nets is not None:
            result["parity_max_abs"] = check_parity(pipelines[REFERENCE], torch_estimator(pipelines[REFERENCE], *nets),
                                                    frames[max(frames)])
        result["frames"] = {}
        for cond in args.conditions:
            with competing_process(cond == "busy"):
                result["frames"][cond] = time_frames(pipelines, frames, args.repeats)
        result["ratios"] = {cond: ratios(f) for cond, f in result["frames"].items()}
        if {"idle", "busy"} <= set(result["frames"]):
            idle, busy = result["frames"]["idle"], result["frames"]["busy"]
            result["busy_over_idle"] = {n: {k: _med(busy[n][k], "total") / _med(idle[n][k], "total") for k in idle[n]}
                                        for n in idle}
        macs = stage_macs(Path(folder))
        result["macs_per_instance"] = macs
        result["peak_gmac_s"] = peak_rates(threads, any(n.startswith("openvino") for n in names), nets is not None)
        result["limit_gmac_s"] = limits(result["peak_gmac_s"])
        first = result["frames"][args.conditions[0]]
        precisions = {k: {s: v["precision"] for s, v in st.items()} for k, st in result["pipelines"].items()}
        result["achieved"] = achieved(first, macs, result["limit_gmac_s"], precisions)
        if "startup" not in skip:
            result["import_s"] = import_times()
            result["construct_s"] = {}
            for name in names:
                if name.startswith("torch"):
                    continue
                backend, precision = name.split("-")
                models = folder8 if precision == "int8" else folder
                result["construct_s"][name] = construct_times(
                    lambda m=models, b=backend, p=precision: Estimator(m, threads=threads, backend=b, precision=p))
        if "predict" not in skip:
            result["predict"] = {name: predict_rates(Path(folder), name, args.predict_scenes,
                                                     predict_configs(threads), tmp / name)
                                 for name in (REFERENCE, "openvino-bf16") if name in names}
        if args.memory_frames > 0:
            result["memory"] = {name: soak_in_child(Path(folder), name, threads, args.memory_frames)
                                for name in (REFERENCE, "openvino-bf16") if name in names}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(report(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
