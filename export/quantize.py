"""Static int8 variant of stage 1: QDQ, per-channel weights, calibrated on real patches.

Run as ``python -m export.quantize --models models --calibration ROOT --patches 64``. It writes
``stage1_int8.onnx`` into the model folder and adds the optional manifest entry ``stage1_int8``
(docs/PERFORMANCE.md), which ``Estimator(precision="int8")`` and ``--precision int8`` run as
stage 1. The fp32 graphs and their entries are left as they are, so fp32 stays the default.
``python -m export.quantize --models models --evaluate ROOT`` compares the two stage-1 graphs on
the ground-truth depth and normals of ROOT (held-out scenes).

Calibration patches are the stage-1 inputs of ``Estimator.estimate`` itself on frames of a
ClearPose-layout root (the training data): the runtime's own crop and normalisation produce
them, so calibration and inference cannot see differently prepared inputs.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import onnx

from transnet_infer.errors import InputError, ModelError, TransNetError
from transnet_infer.models import (
    INT8_ENTRY,
    MANIFEST_NAME,
    METADATA_MANIFEST_KEY,
    METADATA_PRECISION_KEY,
    METADATA_STAGE_KEY,
    ModelSet,
    load_manifest,
    resolve_inside,
    sha256_file,
)

INT8_FILE = f"{INT8_ENTRY}.onnx"
METADATA_CALIBRATION_KEY = "transnet_infer.calibration"
# Patches per calibration batch: bounds the calibrator's memory (it keeps every activation of a batch).
CALIBRATION_BATCH = 8


class _FeedRecorder:
    """Stands in for an Estimator's ModelSet: keeps a copy of every stage-1 feed, then runs it unchanged."""

    def __init__(self, models: ModelSet):
        self._models = models
        self.feeds: list[dict[str, np.ndarray]] = []

    def __getattr__(self, name: str):
        return getattr(self._models, name)

    def run(self, stage: str, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        if stage == "stage1":
            self.feeds.append({k: np.array(v, dtype=np.float32) for k, v in feeds.items()})
        return self._models.run(stage, feeds, chunk)


def calibration_feeds(
    root: str | os.PathLike, model_dir: str | os.PathLike, patches: int, seed: int = 0, threads: int | None = None
) -> dict[str, np.ndarray]:
    """Stage-1 inputs of ``patches`` instances from frames of a ClearPose-layout dataset.

    Parameters
    ----------
    root : path
        Dataset root, set or scene (read with ``transnet_infer.io.ClearPoseDataset``).
    model_dir : path
        The fp32 model folder whose manifest fixes patch size and normalisation.
    patches : int
        Number of patches; frames are visited in a seeded random order (spreading the patches
        over scenes) and every estimable instance of a visited frame is taken, until enough.
    seed : int
        Seed of the frame order.
    threads : int, optional
        onnxruntime threads of the fp32 runs that the estimator makes on the way.

    Returns
    -------
    dict
        ``{"rgb": (patches, 3, P, P), "depth": (patches, 1, P, P)}`` float32, normalised exactly as
        ``Estimator.estimate`` feeds stage 1.

    Raises
    ------
    InputError
        If ``patches`` is not positive or the dataset holds fewer estimable instances.
    """
    from transnet_infer.estimator import Estimator
    from transnet_infer.io import ClearPoseDataset

    if isinstance(patches, bool) or not isinstance(patches, int) or patches < 1:
        raise InputError("patches", f"must be a positive integer, got {patches!r}")
    estimator = Estimator(model_dir, threads=threads)
    recorder = _FeedRecorder(estimator._models)
    # The estimator's pipeline is used as is; only its model calls are observed.
    estimator._models = recorder
    dataset = ClearPoseDataset(root, load_true=False)
    refs = dataset.refs()
    taken = 0
    for index in np.random.default_rng(seed).permutation(len(refs)):
        frame = dataset.load(refs[index])
        categories = {i.object_id: i.category for i in frame.instances}
        if categories:
            estimator.estimate(frame.rgb, frame.depth, frame.K, frame.label, categories)
            taken = sum(len(f["rgb"]) for f in recorder.feeds)
        if taken >= patches:
            break
    if taken < patches:
        raise InputError("patches", f"{root} holds {taken} estimable instances in {len(refs)} frames, {patches} asked")
    return {k: np.concatenate([f[k] for f in recorder.feeds])[:patches] for k in ("rgb", "depth")}


class PatchReader:
    """onnxruntime CalibrationDataReader over stage-1 feeds, ``batch`` patches per call."""

    def __init__(self, feeds: Mapping[str, np.ndarray], batch: int = CALIBRATION_BATCH):
        n = len(next(iter(feeds.values())))
        self._batches: Iterator[dict[str, np.ndarray]] = iter(
            [{k: np.ascontiguousarray(v[s : s + batch]) for k, v in feeds.items()} for s in range(0, n, batch)]
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._batches, None)


def output_head_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the last Conv before each graph output (walking back through non-Conv nodes).

    These heads are kept in float: their outputs are the graph's answers (depth, normals before
    normalisation), which 8-bit activations would round to 1/255 of their range, while each head is
    a 1x1 convolution to 1 or 3 channels that costs nothing next to the rest of the net.
    """
    producer = {out: node for node in model.graph.node for out in node.output}
    heads, stack, seen = [], [o.name for o in model.graph.output], set()
    while stack:
        node = producer.get(stack.pop())
        if node is None or node.name in seen:
            continue
        seen.add(node.name)
        if node.op_type == "Conv":
            heads.append(node.name)
        else:
            stack.extend(node.input)
    return sorted(heads)


def quantize_stage1(
    fp32_path: str | os.PathLike, out_path: str | os.PathLike, feeds: Mapping[str, np.ndarray]
) -> None:
    """Statically quantise a stage-1 graph: QDQ, per-channel int8 weights, uint8 activations (MinMax).

    ``quant_pre_process`` (shape inference, graph optimisation) runs first, as onnxruntime advises,
    without its symbolic pass: that stops on the dynamo-exported graph ("Incomplete symbolic shape
    inference", onnxruntime 1.32), while ONNX's own shape inference gives every intermediate tensor
    its shape (only B is symbolic). Metadata is not touched here (see :func:`add_int8_graph`).
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with tempfile.TemporaryDirectory(prefix="transnet-quant-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre), str(out_path), PatchReader(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=output_head_nodes(onnx.load(str(pre))),
        )


def add_int8_graph(
    model_dir: str | os.PathLike, feeds: Mapping[str, np.ndarray], calibration: Mapping[str, object]
) -> Path:
    """Quantise a model folder's stage 1 and register it as the manifest's ``stage1_int8`` entry.

    Parameters
    ----------
    model_dir : path
        A valid fp32 model folder (checked by loading it first).
    feeds : mapping
        Calibration inputs, see :func:`calibration_feeds`.
    calibration : mapping
        What the calibration was (data, patches, command); stored in the entry and in the graph's
        ``transnet_infer.calibration`` metadata.

    Returns
    -------
    Path
        The int8 graph's path. The folder is verified by ``ModelSet(precision="int8")``
        afterwards; if that fails the previous manifest is restored and the error raised.
    """
    model_dir = Path(model_dir)
    ModelSet(model_dir)  # refuse to quantise a folder that does not verify
    manifest = load_manifest(model_dir)
    manifest_path = model_dir / MANIFEST_NAME
    old_text = manifest_path.read_text(encoding="utf-8")
    tmp = Path(tempfile.mkdtemp(prefix=f".{model_dir.name}-quant-", dir=model_dir.parent))
    try:
        graph = tmp / INT8_FILE
        quantize_stage1(resolve_inside(model_dir, manifest.stage1.file), graph, feeds)
        model = onnx.load(str(graph))
        kept = {p.key: p.value for p in model.metadata_props}
        onnx.helper.set_model_props(model, {
            **kept,
            METADATA_MANIFEST_KEY: json.dumps(manifest.facts(), sort_keys=True),
            METADATA_STAGE_KEY: INT8_ENTRY,
            METADATA_PRECISION_KEY: "int8",
            METADATA_CALIBRATION_KEY: json.dumps(dict(calibration), sort_keys=True),
        })
        onnx.checker.check_model(model)
        onnx.save(model, str(graph))
        entry = {
            "file": INT8_FILE, "sha256": sha256_file(graph),
            "inputs": {k: list(v) for k, v in manifest.stage1.inputs.items()},
            "outputs": {k: list(v) for k, v in manifest.stage1.outputs.items()},
            "precision": "int8", "calibration": dict(calibration),
        }
        new = dict(json.loads(old_text))
        new[INT8_ENTRY] = entry
        (tmp / MANIFEST_NAME).write_text(json.dumps(new, indent=2) + "\n", encoding="utf-8")
        os.replace(graph, model_dir / INT8_FILE)
        os.replace(tmp / MANIFEST_NAME, manifest_path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        ModelSet(model_dir, precision="int8")
    except ModelError:
        manifest_path.write_text(old_text, encoding="utf-8")
        raise
    return model_dir / INT8_FILE


def stage1_metrics(
    model_dir: str | os.PathLike, root: str | os.PathLike, precision: str, threads: int | None = None,
    backend: str = "onnxruntime",
) -> dict[str, dict]:
    """Depth and normal errors of stage 1 against the ground truth of a dataset, in patch space.

    Every annotated instance of every frame goes through ``Estimator.stage1`` with the
    ``precision`` graph (as ``export/train/report.py`` scores stage 1); the ground-truth depth
    and normals are resampled to the same patch (nearest) and scored inside the instance's patch
    mask with ``transnet_infer.evaluation`` (docs/SPEC.md §5.8, §5.9 definitions, pooled over
    patches: an image pixel counts once per patch sample, so this is for comparing graphs, not
    for reporting against the paper).

    Returns
    -------
    dict
        ``{"depth": DepthMetrics.to_dict(), "normals": NormalMetrics.to_dict(), "patches": n}``.
    """
    import cv2

    from transnet_infer.estimator import Estimator
    from transnet_infer.evaluation import DepthAccumulator, NormalAccumulator
    from transnet_infer.io import ClearPoseDataset
    from transnet_infer.pipeline import crop

    estimator = Estimator(model_dir, threads=threads, precision=precision, backend=backend)
    depth_acc, normal_acc, patches = DepthAccumulator(), NormalAccumulator(), 0
    dataset = ClearPoseDataset(root, load_true=True)
    for ref in dataset.refs():
        frame = dataset.load(ref)
        categories = {i.object_id: i.category for i in frame.instances}
        found, _ = estimator.stage1(frame.rgb, frame.depth, frame.label, categories)
        for p in found:
            depth_acc.add(p.completed_depth, crop.crop_patch(frame.depth_true, p.box, cv2.INTER_NEAREST), p.mask)
            normal_acc.add(p.normals, crop.crop_patch(frame.normals, p.box, cv2.INTER_NEAREST), p.mask)
        patches += len(found)
    return {"depth": depth_acc.result().to_dict(), "normals": normal_acc.result().to_dict(), "patches": patches}


def _print_comparison(model_dir: Path, root: Path, threads: int | None) -> None:
    rows = {p: stage1_metrics(model_dir, root, p, threads) for p in ("fp32", "int8")}
    print(f"stage 1 on {root} ({rows['fp32']['patches']} patches, patch space), fp32 -> int8:")
    for group in ("depth", "normals"):
        for key, value in rows["fp32"][group].items():
            if key != "n_pixels":
                print(f"  {group} {key:<12} {value:10.5f} -> {rows['int8'][group][key]:10.5f}")
    mae32, mae8 = rows["fp32"]["depth"]["mae_m"], rows["int8"]["depth"]["mae_m"]
    print(f"  depth MAE change: {100 * (mae8 - mae32) / mae32:+.1f} %")


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m export.quantize", description=__doc__.split("\n")[0])
    parser.add_argument("--models", required=True, type=Path, help="fp32 model folder; the int8 graph is added to it")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--calibration", type=Path, help="ClearPose-layout root of training frames: quantise")
    mode.add_argument("--evaluate", type=Path, metavar="ROOT",
                      help="compare the folder's fp32 and int8 stage 1 on ROOT's ground truth (held-out scenes)")
    parser.add_argument("--patches", type=int, default=64, help="calibration patches (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the order frames are visited in")
    parser.add_argument("--threads", type=int, help="onnxruntime threads while collecting patches")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse_args(argv)
    try:
        if args.evaluate is not None:
            _print_comparison(args.models, args.evaluate, args.threads)
            return 0
        feeds = calibration_feeds(args.calibration, args.models, args.patches, args.seed, args.threads)
        calibration = {
            "data": str(args.calibration), "patches": args.patches, "seed": args.seed, "method": "minmax",
            "command": shlex.join(["python", "-m", "export.quantize", *argv]),
        }
        path = add_int8_graph(args.models, feeds, calibration)
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path} ({args.patches} calibration patches) and its '{INT8_ENTRY}' manifest entry")
    return 0


if __name__ == "__main__":
    sys.exit(main())
