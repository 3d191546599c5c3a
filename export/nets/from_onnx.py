"""Rebuild the torch nets of a model folder from its ONNX graphs' initializers.

The shipped graphs are all that ships: their torch checkpoints stay on the training machine. To
run the same weights in torch (benchmarks/speed.py) or to export them again (export/to_onnx.py),
the weights are read back from the graphs. The exporter names each initializer after the
parameter it came from, except where it rewrote the operator:

- ``nn.Linear`` becomes ``MatMul`` by an unnamed (in, out) constant, then ``Add`` of
  ``<module>.bias``: the weight is the transposed constant feeding the MatMul before that Add;
  the last layer of each decoder becomes ``Gemm`` with ``<module>.weight`` (transB = 1).
- A Linear whose weight the forward pass slices (the decoders' first layers, applied in a
  per-point and a per-instance part) keeps ``<module>.weight`` and ``<module>.bias``.
- ``Conv2d`` (no bias) + ``BatchNorm2d`` in eval mode is folded into one ``Conv`` with
  ``<conv>.weight`` and ``<conv>.weight_bias``: the conv takes the folded weight and the batch
  norm becomes the identity plus that bias (mean 0, variance 1 - eps, scale 1).

Every parameter and buffer of the net must be given by the graph (``load_state_dict(strict=True)``),
so a graph of another architecture or width is refused rather than half loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from onnx import numpy_helper
from torch import nn

from export.nets import DepthNet, NormalNet, PointformerNet, Stage1Net
from export.nets.point_inputs import NORMALIZED_DIM, masked_for_export
from transnet_infer.errors import ModelError
from transnet_infer.models import load_manifest
from transnet_infer.pipeline.points import POINT_FEATURES


def _graph(path: Path):
    import onnx

    model = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    producer = {out: node for node in model.graph.node for out in node.output}
    return model.graph.node, init, producer


def _state(net: nn.Module, path: Path) -> dict[str, torch.Tensor]:
    nodes, init, producer = _graph(path)
    modules = dict(net.named_modules())
    state: dict[str, np.ndarray] = {}
    for node in nodes:
        if node.op_type == "Conv" and node.input[1] in init:
            name = node.input[1].removesuffix(".weight")
            conv = modules.get(name)
            if not isinstance(conv, nn.Conv2d):
                continue
            state[f"{name}.weight"] = init[node.input[1]]
            bias = init[node.input[2]] if len(node.input) > 2 and node.input[2] in init else None
            if conv.bias is not None:
                state[f"{name}.bias"] = bias
                continue
            parent, idx = name.rsplit(".", 1)
            bn_name = f"{parent}.{int(idx) + 1}"
            bn = modules.get(bn_name)
            if not isinstance(bn, nn.BatchNorm2d) or bias is None:
                raise ValueError(f"{path.name}: conv {name} has no bias and no BatchNorm after it to fold back")
            c = bias.shape[0]
            state |= {f"{bn_name}.weight": np.ones(c, np.float32), f"{bn_name}.bias": bias,
                      f"{bn_name}.running_mean": np.zeros(c, np.float32),
                      f"{bn_name}.running_var": np.full(c, 1.0 - bn.eps, np.float32),
                      f"{bn_name}.num_batches_tracked": np.array(0, np.int64)}
        elif node.op_type == "Gemm" and node.input[1] in init:
            name = node.input[1].removesuffix(".weight")
            transposed = any(a.name == "transB" and a.i == 1 for a in node.attribute)
            w = init[node.input[1]]
            state[f"{name}.weight"] = w if transposed else w.T
            state[f"{name}.bias"] = init[node.input[2]]
        elif node.op_type == "Add":
            bias = next((i for i in node.input if i in init and i.endswith(".bias")), None)
            if bias is None or not isinstance(modules.get(bias.removesuffix(".bias")), nn.Linear):
                continue
            other = next(i for i in node.input if i != bias)
            matmul = producer.get(other)
            if matmul is None or matmul.op_type != "MatMul" or matmul.input[1] not in init:
                # A weight used in parts (the decoders' first layers) keeps its own name: taken below.
                continue
            state[bias.removesuffix(".bias") + ".weight"] = init[matmul.input[1]].T
            state[bias] = init[bias]
    # What the exporter kept under its own name: LayerNorm scales and shifts, unfused biases.
    for key in net.state_dict():
        if key not in state and key in init:
            state[key] = init[key]
    return {k: torch.from_numpy(np.array(v, copy=True)) for k, v in state.items()}


def stage1_from_onnx(folder: str | Path) -> Stage1Net:
    """The stage-1 torch net (default widths, eval mode) with the weights of the folder's graph:
    any model folder, whatever its stage 2."""
    from transnet_infer.models import load_manifest

    folder = Path(folder)
    m = load_manifest(folder)
    stage1 = Stage1Net(DepthNet(), NormalNet())
    stage1.load_state_dict(_state(stage1, folder / m.stage1.file), strict=True)
    return stage1.eval()


def nets_from_onnx(folder: str | Path) -> tuple[Stage1Net, nn.Module]:
    """(stage 1, stage 2) torch modules in eval mode with the weights of the folder's fp32 graphs.

    Stage 2 is the module that was exported: the ``PointformerNet`` itself, or, for a feature
    variant or per-instance input normalisation (manifest ``provenance.active_point_features``
    and ``provenance.training.stage2.input_norm``), the ``MaskedStage2`` around it. The nets have
    the default widths (those of every shipped model); a graph of other widths fails in
    ``load_state_dict`` with the names and shapes that disagree, and a stage 2 of another
    embedding than the Pointformer (manifest ``provenance.stage2_embedding``) is refused.
    """
    folder = Path(folder)
    m = load_manifest(folder)
    embedding = m.provenance.get("stage2_embedding", "pointformer")
    if embedding != "pointformer":
        raise ModelError(folder / "manifest.json", f"stage 2 is a {embedding!r} net: only a Pointformer stage 2 "
                                                   "is rebuilt from its graph")
    active = tuple(m.provenance.get("active_point_features", POINT_FEATURES))
    input_norm = m.provenance.get("training", {}).get("stage2", {}).get("input_norm", "none")
    net = PointformerNet(num_categories=len(m.categories),
                         **({"point_dim": NORMALIZED_DIM} if input_norm == "instance" else {}))
    stage2 = masked_for_export(net, active, input_norm)
    stage2.load_state_dict(_state(stage2, folder / m.stage2.file), strict=True)
    return stage1_from_onnx(folder), stage2.eval()
