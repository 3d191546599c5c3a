"""onnxruntime backend: one InferenceSession per graph, built from the hashed bytes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..errors import ModelError
from . import TensorInfo, run_chunked

_DTYPES = {"tensor(float)": "float32", "tensor(double)": "float64", "tensor(int64)": "int64"}


def check_providers(providers: Sequence[str] | None, where: object) -> list[str]:
    """The providers to ask for (default: CPU); ModelError naming ``where`` if one is not available."""
    available = ort.get_available_providers()
    requested = list(providers) if providers else ["CPUExecutionProvider"]
    unknown = [p for p in requested if p not in available]
    if unknown:
        raise ModelError(where, f"providers {unknown} are not available here (available: {available})")
    return requested


def _tensors(args) -> tuple[TensorInfo, ...]:
    return tuple(
        TensorInfo(a.name, tuple(d if isinstance(d, int) and d >= 0 else -1 for d in a.shape),
                   _DTYPES.get(a.type, a.type))
        for a in args
    )


class OnnxRuntimeGraph:
    """A session of one graph. ``InferenceSession.run`` is thread-safe, so one session serves all threads."""

    def __init__(self, data: bytes, path: Path, threads: int | None, providers: Sequence[str] | None):
        requested = check_providers(providers, path.parent)
        opts = ort.SessionOptions()
        if threads is not None:
            opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # Pool threads wait for work asleep, never spinning: beside one busy process a spinning
        # pool took 2.35x its idle frame time, a sleeping one 1.75x, for 5 % more when the
        # machine is idle (docs/PERFORMANCE.md). A robot's CPU is shared, so sleeping is the
        # default. (Each session has its own pool; without force_spinning_stop the threads of
        # the stage that had just run would spin on the cores the next one needs.)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.force_spinning_stop", "1")
        try:
            self._session = ort.InferenceSession(data, sess_options=opts, providers=requested)
        except Exception as e:  # onnxruntime raises its own exception types for unparsable graphs
            raise ModelError(path, f"onnxruntime cannot load the graph: {e}") from e
        self.inputs = _tensors(self._session.get_inputs())
        self.outputs = _tensors(self._session.get_outputs())
        self.metadata: Mapping[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        self.providers = tuple(self._session.get_providers())
        self.device = ", ".join(self.providers)
        # onnxruntime computes float operators in the graph's own type; int8 graphs say so in
        # their metadata (models.py checks it).
        self.precision = "fp32"
        self._names = [o.name for o in self.outputs]

    def run(self, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        return run_chunked(lambda part: self._session.run(self._names, part), self._names, feeds, chunk)
