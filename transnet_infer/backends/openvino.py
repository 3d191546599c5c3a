"""OpenVINO backend (the optional ``[openvino]`` extra): fp32, bf16 and int8 on the CPU's matrix engines.

Imported only when ``backend="openvino"`` is asked for (or ``info`` lists what is available),
so the default runtime never loads it.
"""

from __future__ import annotations

import html
import re
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError, ModelError
from . import TensorInfo, run_chunked

try:
    import openvino as ov
except ImportError as exc:
    raise MissingDependencyError("openvino", "openvino", "backend='openvino'") from exc

DEVICE = "CPU"
# Compiled shapes kept per graph (least recently used dropped first): a frame's instance count
# picks the shape, so a few cover a robot's scenes and a batch run's chunks.
MAX_SHAPES = 16
_HINTS = {"fp32": "f32", "bf16": "bf16"}
_NAMES = {"f32": "fp32", "bf16": "bf16", "f16": "fp16"}
# The learned layers: what a bf16 graph is for. Everything upstream of every one of them works on
# the raw inputs (docs/PERFORMANCE.md, "bf16 and the graph inputs").
_LEARNED = frozenset({"MatMul", "Convolution", "GroupConvolution", "ConvolutionBackpropData"})
_NOT_COMPUTED = frozenset({"Parameter", "Constant", "Result"})
# IR layers (they do not nest) and the attribute that pins one to fp32.
_LAYER = re.compile(r'(?P<head><layer\b[^>]*\bname="(?P<name>[^"]*)"[^>]*(?<!/)>).*?</layer>', re.DOTALL)
_PRECISE = '<attribute name="precise" version="0" />'
_core: ov.Core | None = None
_core_lock = threading.Lock()


def core() -> ov.Core:
    """The process's one OpenVINO Core (compiling on it from several threads is safe)."""
    global _core
    with _core_lock:
        if _core is None:
            _core = ov.Core()
        return _core


def bf16_capable() -> bool:
    """Whether OpenVINO's CPU plugin has bf16 kernels on this CPU (AVX-512 BF16 or AMX-BF16)."""
    return "BF16" in core().get_property(DEVICE, "OPTIMIZATION_CAPABILITIES")


def version() -> str:
    return ov.__version__


def _tensors(ports) -> tuple[TensorInfo, ...]:
    return tuple(
        TensorInfo(p.get_any_name(), tuple(d.get_length() if d.is_static else -1 for d in p.get_partial_shape()),
                   np.dtype(p.get_element_type().to_dtype()).name)
        for p in ports
    )


def input_side(model: ov.Model) -> set[str]:
    """Friendly names of the operators that compute on the graph inputs before any learned layer.

    These are the operators that no MatMul or convolution feeds, directly or through others:
    for stage 2 the per-instance normalisation of the point features (centring the unit rays,
    whose spread is a few hundredths, loses most of its digits in bf16's 8-bit mantissa), for
    stage 1 the plumbing ahead of the first convolution.
    """
    downstream: set[str] = set()
    found: set[str] = set()
    for op in model.get_ordered_ops():
        kind, name = op.get_type_name(), op.get_friendly_name()
        if kind in _NOT_COMPUTED:
            continue
        if kind in _LEARNED or any(i.get_source_output().get_node().get_friendly_name() in downstream
                                   for i in op.inputs()):
            downstream.add(name)
        else:
            found.add(name)
    return found


def keep_fp32(model: ov.Model, names: set[str]) -> ov.Model:
    """A copy of ``model`` whose operators ``names`` compute in fp32 whatever the inference precision.

    OpenVINO's mark for this (the ``precise`` runtime attribute) cannot be set from Python, but
    its IR reader makes it: the model goes through IR once (a private temporary folder, read
    back whole into memory), with the attribute added to those layers.
    """
    if not names:
        return model
    with tempfile.TemporaryDirectory(prefix="transnet-openvino-") as tmp:
        xml_path, bin_path = Path(tmp, "graph.xml"), Path(tmp, "graph.bin")
        ov.save_model(model, str(xml_path), compress_to_fp16=False)
        xml = xml_path.read_text(encoding="utf-8")
        weights = bin_path.read_bytes() if bin_path.exists() else b""
    marked: set[str] = set()

    def mark(layer: re.Match) -> str:
        text = layer.group(0)
        name = html.unescape(layer.group("name"))
        if name not in names:
            return text
        marked.add(name)
        if "<rt_info>" in text:
            return text.replace("<rt_info>", "<rt_info>" + _PRECISE, 1)
        head = layer.group("head")
        return head + f"<rt_info>{_PRECISE}</rt_info>" + text[len(head):]

    xml = _LAYER.sub(mark, xml)
    if marked != names:
        raise RuntimeError(f"layers not found in the IR: {sorted(names - marked)[:5]}")
    return core().read_model(model=xml.encode("utf-8"), weights=ov.Tensor(np.frombuffer(weights, np.uint8)))


class _Compiled:
    """One compiled model and its pool of infer requests.

    An infer request holds its own input and output buffers, so a thread takes one from the pool
    for the duration of a call; the pool grows only to the number of threads that ever ran at
    once, which bounds its memory.
    """

    def __init__(self, compiled):
        self.compiled = compiled
        self.ports = list(compiled.outputs)
        self._idle: list = []
        self._lock = threading.Lock()

    @contextmanager
    def request(self) -> Iterator:
        with self._lock:
            req = self._idle.pop() if self._idle else None
        if req is None:
            req = self.compiled.create_infer_request()
        try:
            yield req
        finally:
            with self._lock:
                self._idle.append(req)


class OpenVINOGraph:
    """One graph for the CPU, compiled once per input shape that it is called with.

    The graphs have dynamic batch and point axes; OpenVINO's kernels for a static shape are
    faster (docs/PERFORMANCE.md, "Static shapes"), so each shape met is compiled
    with its axes fixed, on first use, and kept (at most ``MAX_SHAPES``). Every call of a shape
    runs the same compiled model, so answers are bit-identical whichever thread asks.
    """

    def __init__(self, data: bytes, path: Path, compute: str, threads: int | None):
        c = core()
        try:
            # From memory: the bytes that were hashed are the bytes compiled.
            model = c.read_model(model=data)
        except Exception as e:  # OpenVINO raises RuntimeError subclasses of its own for bad graphs
            raise ModelError(path, f"OpenVINO cannot load the graph: {e}") from e
        if compute == "bf16":
            try:
                model = keep_fp32(model, input_side(model))
            except Exception as e:  # as above
                raise ModelError(path, f"OpenVINO cannot mark the graph's input side fp32: {e}") from e
        self.inputs = _tensors(model.inputs)
        self.outputs = _tensors(model.outputs)
        # ONNX metadata_props land in the model's runtime info under "framework".
        keys = list(model.get_rt_info()["framework"]) if model.has_rt_info("framework") else []
        self.metadata: Mapping[str, str] = {k: model.get_rt_info(["framework", k]).astype(str) for k in keys}
        self._config = {
            # Explicit also for fp32: on a CPU with bf16, OpenVINO's default is bf16.
            "INFERENCE_PRECISION_HINT": _HINTS[compute],
            "PERFORMANCE_HINT": "LATENCY",
            # One stream: one copy of the graph, the same kernels for every call.
            "NUM_STREAMS": "1",
        }
        if threads is not None:
            self._config["INFERENCE_NUM_THREADS"] = threads
        self._model, self._path = model, path
        self._shapes: OrderedDict[tuple, _Compiled] = OrderedDict()
        self._shapes_lock = threading.Lock()
        # One instance of the manifest's shape (dynamic axes at 1) now: a graph that does not
        # compile is refused when the models are loaded, not at the first frame.
        first = self._compiled_for({i.name: tuple(1 if d < 0 else d for d in i.shape) for i in self.inputs})
        hint = first.compiled.get_property("INFERENCE_PRECISION_HINT")
        self.precision = _NAMES.get(hint.get_type_name(), hint.get_type_name())
        self.device = f"{DEVICE} ({c.get_property(DEVICE, 'FULL_DEVICE_NAME')})"
        self._names = [o.name for o in self.outputs]

    def _compiled_for(self, shapes: Mapping[str, tuple[int, ...]]) -> _Compiled:
        key = tuple(sorted(shapes.items()))
        with self._shapes_lock:
            found = self._shapes.get(key)
            if found is not None:
                self._shapes.move_to_end(key)
                return found
            model = self._model.clone()
            try:
                model.reshape({name: list(shape) for name, shape in shapes.items()})
                found = _Compiled(core().compile_model(model, DEVICE, self._config))
            except Exception as e:  # OpenVINO raises RuntimeError subclasses of its own
                raise ModelError(self._path, f"OpenVINO cannot compile the graph for shapes {dict(shapes)}: {e}") from e
            self._shapes[key] = found
            if len(self._shapes) > MAX_SHAPES:
                self._shapes.popitem(last=False)
            return found

    def _call(self, part: dict[str, np.ndarray]) -> list[np.ndarray]:
        compiled = self._compiled_for({k: v.shape for k, v in part.items()})
        with compiled.request() as req:
            # share_outputs=False (the default): the results are copies, valid after the request
            # goes back to the pool.
            result = req.infer(part, share_inputs=True)
            return [result[p] for p in compiled.ports]

    def run(self, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        return run_chunked(self._call, self._names, feeds, chunk)
