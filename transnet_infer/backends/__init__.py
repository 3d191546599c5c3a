"""Inference backends behind one small interface: compile a graph from bytes, describe it, run it.

``models.ModelSet`` reads and hashes each graph, then hands the very bytes it hashed to
:func:`compile_graph`; every check on the result (inputs, outputs, metadata) is written once, in
models.py, against the neutral :class:`TensorInfo` and metadata map that each backend reports.

- ``onnxruntime`` (backends/onnxruntime.py): the required runtime; fp32, and int8 through the
  folder's optional QDQ stage-1 graph.
- ``openvino`` (backends/openvino.py): the optional ``[openvino]`` extra, imported only when it
  is asked for; fp32, bf16 (AMX / AVX-512 BF16) and int8.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import InputError

BACKENDS = ("onnxruntime", "openvino")
PRECISIONS = ("fp32", "bf16", "int8")
DEFAULT_BACKEND = "onnxruntime"
# The CPU flags (/proc/cpuinfo) that decide what the matrix engines can do; `info` prints them.
CPU_FLAGS = ("avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


@dataclass(frozen=True)
class TensorInfo:
    """A graph input or output as a backend reports it: -1 marks a dynamic axis."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy's name: "float32", ...


@dataclass(frozen=True)
class StagePlan:
    """What one stage runs: the manifest's graph entry and the precision its float ops compute in."""

    entry: str
    compute: str  # "fp32" or "bf16": the inference precision of the graph's float operators


class CompiledGraph(Protocol):
    """One compiled graph. ``run`` is safe to call from any number of threads at once."""

    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]
    metadata: Mapping[str, str]
    precision: str  # what its float operators actually compute in, as the backend reports it
    device: str

    def run(self, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]: ...


def check_choice(backend: object, precision: object) -> tuple[str, str]:
    """Validate the names; InputError naming ``backend`` or ``precision``."""
    if backend not in BACKENDS:
        raise InputError("backend", f"must be one of {BACKENDS}, got {backend!r}")
    if precision not in PRECISIONS:
        raise InputError("precision", f"must be one of {PRECISIONS}, got {precision!r}")
    return backend, precision


def plan(backend: str, precision: str, bf16_capable: bool) -> dict[str, StagePlan]:
    """The graph and compute precision of each stage for a (backend, precision) choice.

    int8 replaces stage 1 by the folder's QDQ graph; stage 2 has no int8 graph (it spends 40 % of
    its time outside matrix products, docs/PERFORMANCE.md), so it runs in the backend's fastest
    float precision: fp32 on onnxruntime, bf16 on OpenVINO where the CPU has it.
    """
    if backend == "onnxruntime" and precision == "bf16":
        raise InputError(
            "precision", "'bf16' runs only with backend='openvino' (onnxruntime's CPU provider has no bf16 kernels)"
        )
    if precision == "bf16" and not bf16_capable:
        raise InputError("precision", "'bf16' needs a CPU with AVX-512 BF16 or AMX-BF16, and OpenVINO finds neither")
    float_compute = "bf16" if backend == "openvino" and precision != "fp32" and bf16_capable else "fp32"
    stage1 = "stage1_int8" if precision == "int8" else "stage1"
    return {"stage1": StagePlan(stage1, float_compute), "stage2": StagePlan("stage2", float_compute)}


def compile_graph(
    backend: str,
    data: bytes,
    path: Path,
    compute: str,
    threads: int | None,
    providers: Sequence[str] | None,
) -> CompiledGraph:
    """Compile ``data`` (the bytes that were hashed) on ``backend``; ModelError naming ``path`` if it cannot."""
    if backend == "openvino":
        from . import openvino

        return openvino.OpenVINOGraph(data, path, compute, threads)
    from . import onnxruntime

    return onnxruntime.OnnxRuntimeGraph(data, path, threads, providers)


def run_chunked(
    call: Callable[[dict[str, np.ndarray]], list[np.ndarray]],
    names: Sequence[str],
    feeds: Mapping[str, np.ndarray],
    chunk: int,
) -> dict[str, np.ndarray]:
    """``call`` on slices of at most ``chunk`` instances along axis 0; outputs concatenated in order.

    Chunks bound the backends' working memory by ``chunk``, whatever the number of instances.
    """
    n = next(iter(feeds.values())).shape[0]
    parts = []
    for s in range(0, n, chunk):
        part = {k: np.ascontiguousarray(v[s : s + chunk], dtype=np.float32) for k, v in feeds.items()}
        parts.append(call(part))
    return {name: np.concatenate([p[i] for p in parts], axis=0) for i, name in enumerate(names)}


def cpu_flags() -> dict[str, bool] | None:
    """Which of :data:`CPU_FLAGS` the CPU has, from /proc/cpuinfo; None where that cannot be read."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            have = set(line.partition(":")[2].split())
            return {f: f in have for f in CPU_FLAGS}
    return None


def available_pairs(has_int8_graph: bool) -> dict[str, dict[str, str]]:
    """Per backend and precision: "yes", or why that pair cannot run here (imports OpenVINO if installed)."""
    int8 = "yes" if has_int8_graph else "no 'stage1_int8' graph in the model folder (python -m export.quantize)"
    pairs = {"onnxruntime": {"fp32": "yes", "bf16": "no bf16 kernels in onnxruntime's CPU provider", "int8": int8}}
    try:
        from . import openvino
    except ImportError:
        missing = "not installed: pip install 'transnet-infer[openvino]'"
        pairs["openvino"] = dict.fromkeys(PRECISIONS, missing)
        return pairs
    pairs["openvino"] = {
        "fp32": "yes",
        "bf16": "yes" if openvino.bf16_capable() else "the CPU has neither AVX-512 BF16 nor AMX-BF16",
        "int8": int8,
    }
    return pairs
