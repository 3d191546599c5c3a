"""Export both stages to ONNX with the manifest of docs/ARCHITECTURE.md.

Run as ``python -m export.to_onnx --out models --patch-size 128 --num-points 512 --seed 0
(--dataset ROOT | --mean-sizes JSON) [--checkpoint-stage1 PATH --checkpoint-stage2 PATH]``, or
``python -m export.to_onnx --out models --from-models models --run-dir RUN`` to export a model
folder's own weights again (read back from its graphs, export/nets/from_onnx.py) with this
version of the nets' forward pass, keeping its constants and provenance.

The format version, the metadata keys, the point features and the hash are the runtime's
(transnet_infer.models, transnet_infer.pipeline.points): what is written is what is checked.
Provenance never holds an absolute path (it ships to users): paths in it are written relative to
the run folder (``run_dir``, default the working directory).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import onnx
import torch
from torch import nn

from export.nets import (
    STAGE1_INPUTS,
    STAGE1_OUTPUTS,
    STAGE2_INPUTS,
    STAGE2_OUTPUTS,
    DepthNet,
    NormalNet,
    PointformerNet,
    Stage1Net,
    stage2_from_config,
)
from export.nets.stage2 import NUM_POINT_FEATURES
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import InputError, ModelError, TransNetError
from transnet_infer.models import (
    DEFAULT_REST_WEIGHT,
    FORMAT_VERSION,
    METADATA_MANIFEST_KEY,
    METADATA_STAGE_KEY,
    X_AXIS_SOURCES,
    rest_weight_allowed,
    sha256_file,
    x_axis_allowed,
)
from transnet_infer.pipeline.points import POINT_FEATURES

OPSET = 18
EXAMPLE_BATCH = 2  # torch.export specialises sizes 0 and 1; an example of 2 keeps B symbolic
DEFAULT_RGB_MEAN = (0.485, 0.456, 0.406)
DEFAULT_RGB_STD = (0.229, 0.224, 0.225)
DEFAULT_DEPTH_NORM: Mapping[str, float] = {"range_min": 0.1, "range_max": 3.0, "margin": 0.1, "min_span": 0.2}
# The container's x is the longer side of a box (docs/SPEC.md §1.4): its points' footprint gives it
# on shapes the network never saw, where the x decoder does not (docs/RESULTS.md, "The container's x
# axis from its footprint"). Every other category takes the network's x.
DEFAULT_X_AXES: Mapping[str, str] = {"container": "footprint"}
# How far an upright instance's centre moves toward resting on its support plane (docs/SPEC.md
# §2.7), per category; unnamed ones take the runtime's DEFAULT_REST_WEIGHT (half way). The bottle's
# height, which the rested centre inherits, is stage 2's least reliable: on training scenes its 2cm
# fell at every weight above 0, the other categories' rose (docs/RESULTS.md, "t from the support
# plane").
DEFAULT_REST_WEIGHTS: Mapping[str, float] = {"bottle": 0.0}
PROVENANCE_REQUIRED = ("trained", "data_seed", "data", "command")
CHECKPOINT_FORMATS = {stage: f"transnet_infer.checkpoint.{stage}" for stage in ("stage1", "stage2")}
_BUILDERS = {"stage1": Stage1Net.from_config, "stage2": stage2_from_config}


# An absolute POSIX path inside a provenance string: "/" at the start or after a space, "=", quote
# or bracket, up to the next separator.
_ABSOLUTE_PATH = re.compile(r"(?:(?<=^)|(?<=[\s=('\"\[]))/[^\s,;:'\")\]]+")


def portable_provenance(value: object, run_dir: str | os.PathLike) -> object:
    """``value`` with every absolute path in its strings rewritten relative to ``run_dir``.

    The manifest ships with the models: the training machine's folders mean nothing elsewhere,
    while paths relative to the run folder (``.`` itself, ``../synth`` for a dataset beside it)
    still say which run and which data set.
    """
    if isinstance(value, str):
        return _ABSOLUTE_PATH.sub(lambda m: os.path.relpath(m.group(0), run_dir), value)
    if isinstance(value, Mapping):
        return {k: portable_provenance(v, run_dir) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable_provenance(v, run_dir) for v in value]
    return value


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=10, check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _finite_floats(name: str, values: object, length: int, positive: bool = False) -> list[float]:
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError) as exc:
        raise InputError(name, f"expected {length} numbers, got {values!r}") from exc
    if len(out) != length:
        raise InputError(name, f"expected {length} numbers, got {len(out)}")
    if not all(math.isfinite(v) and (v > 0 or not positive) for v in out):
        raise InputError(name, f"values must be finite{' and > 0' if positive else ''}, got {out}")
    return out


def _category_table(mean_sizes: Mapping[str, Sequence[float]], x_axes: Mapping[str, str],
                    rest_weights: Mapping[str, float]) -> list[dict]:
    known = {c.name for c in CATEGORIES}
    for argument, table in (("mean_sizes", mean_sizes), ("x_axes", x_axes), ("rest_weights", rest_weights)):
        unknown = sorted(set(table) - known)
        if unknown:
            raise InputError(argument, f"unknown categories {unknown}; known {sorted(known)}")
    missing = [c.name for c in CATEGORIES if c.name not in mean_sizes]
    if missing:
        raise InputError("mean_sizes", f"no mean size for categories {missing}")
    rows = []
    for c in CATEGORIES:
        x_axis = x_axes.get(c.name, "network")
        if not x_axis_allowed(x_axis, c.symmetry):
            raise InputError(f"x_axes[{c.name!r}]", f"must be one of {X_AXIS_SOURCES} ('footprint' only for a "
                                                    f"category with an x axis), got {x_axis!r}")
        rest_weight = rest_weights.get(c.name, DEFAULT_REST_WEIGHT)
        if not rest_weight_allowed(rest_weight):
            raise InputError(f"rest_weights[{c.name!r}]", f"must be a number in [0, 1], got {rest_weight!r}")
        rows.append({"id": c.id, "name": c.name, "symmetry": c.symmetry,
                     "mean_size": _finite_floats(f"mean_sizes[{c.name!r}]", mean_sizes[c.name], 3, positive=True),
                     "x_axis": x_axis, "rest_weight": float(rest_weight)})
    return rows


def _check_depth_norm(depth_norm: Mapping[str, float]) -> dict[str, float]:
    if set(depth_norm) != set(DEFAULT_DEPTH_NORM):
        raise InputError("depth_norm", f"keys must be {sorted(DEFAULT_DEPTH_NORM)}, got {sorted(depth_norm)}")
    out = {k: _finite_floats(f"depth_norm[{k!r}]", [depth_norm[k]], 1)[0] for k in DEFAULT_DEPTH_NORM}
    if not 0 < out["range_min"] < out["range_max"]:
        raise InputError("depth_norm", f"need 0 < range_min < range_max, got {out}")
    if out["margin"] < 0 or out["min_span"] <= 0:
        raise InputError("depth_norm", f"need margin >= 0 and min_span > 0, got {out}")
    return out


def _graph_shapes(values: Sequence[onnx.ValueInfoProto]) -> dict[str, list[int]]:
    """Names and shapes of graph inputs or outputs, -1 for a dynamic (symbolic) axis."""
    return {
        v.name: [d.dim_value if d.HasField("dim_value") else -1 for d in v.type.tensor_type.shape.dim]
        for v in values
    }


def _export_graph(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    names: tuple[Sequence[str], Sequence[str]],
    dynamic_axes: Mapping[str, Mapping[int, torch.export.Dim]],
    path: Path,
) -> None:
    with warnings.catch_warnings():
        # The exporter warns once per input that shares a Dim with another; sharing is intended.
        warnings.filterwarnings("ignore", message=".*will not be used, since it shares the same shape")
        torch.onnx.export(
            module, example, str(path), dynamo=True, external_data=False, opset_version=OPSET,
            input_names=list(names[0]), output_names=list(names[1]),
            dynamic_shapes=dict(dynamic_axes), verbose=False,
        )


def _drop_machine_paths(graph: onnx.GraphProto) -> None:
    """Remove the node annotations that name files of this machine (the exporter's
    ``pkg.torch.onnx.stack_trace``: source paths of torch and of this checkout); the graph ships."""
    for node in graph.node:
        keep = [(p.key, p.value) for p in node.metadata_props if not _ABSOLUTE_PATH.search(p.value)]
        del node.metadata_props[:]
        for key, value in keep:
            node.metadata_props.add(key=key, value=value)
        if _ABSOLUTE_PATH.search(node.doc_string):
            node.doc_string = ""
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                _drop_machine_paths(attr.g)


def _stamp(path: Path, stage: str, facts: str, expected: Mapping[str, Mapping[str, list[int]]]) -> dict:
    """Write the manifest facts into the graph's metadata_props, check its interface, and
    return its manifest entry (file, sha256, inputs, outputs)."""
    model = onnx.load(str(path))
    shapes = {"inputs": _graph_shapes(model.graph.input), "outputs": _graph_shapes(model.graph.output)}
    for side in ("inputs", "outputs"):
        if shapes[side] != expected[side]:
            raise ModelError(path, f"exported {side} {shapes[side]} differ from {expected[side]}")
    _drop_machine_paths(model.graph)
    ours = {METADATA_MANIFEST_KEY: facts, METADATA_STAGE_KEY: stage}
    kept = {p.key: p.value for p in model.metadata_props if p.key not in ours}
    onnx.helper.set_model_props(model, {**kept, **ours})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return {"file": path.name, "sha256": sha256_file(path), **shapes}


def export_models(
    out_dir: str | os.PathLike,
    stage1_module: nn.Module,
    stage2_module: nn.Module,
    *,
    patch_size: int,
    num_points: int,
    mean_sizes: Mapping[str, Sequence[float]],
    provenance: Mapping[str, object],
    crop_scale: float = 1.2,
    min_crop_px: int = 16,
    rgb_mean: Sequence[float] = DEFAULT_RGB_MEAN,
    rgb_std: Sequence[float] = DEFAULT_RGB_STD,
    depth_norm: Mapping[str, float] = DEFAULT_DEPTH_NORM,
    run_dir: str | os.PathLike | None = None,
    x_axes: Mapping[str, str] = DEFAULT_X_AXES,
    rest_weights: Mapping[str, float] = DEFAULT_REST_WEIGHTS,
) -> Path:
    """Export both stages and write ``stage1.onnx``, ``stage2.onnx`` and ``manifest.json``.

    Parameters
    ----------
    out_dir : path
        Model folder; created if missing. Files are written to a temporary sibling folder and
        moved in only once all three exist, the manifest last, so a failed export leaves the
        folder as it was.
    stage1_module, stage2_module : nn.Module
        ``Stage1Net`` and a stage-2 net (``export.nets.Stage2Net``), or modules with the same
        signatures; exported in eval mode, their training flag restored afterwards.
    patch_size, num_points : int
        P and the default N. P must be a multiple of ``stage1_module.size_multiple``.
    mean_sizes : mapping
        Category name -> full box extents (sx, sy, sz) in metres, for every SPEC category.
    provenance : mapping
        Must hold ``trained``, ``data_seed``, ``data``, ``command``; may hold more.
        ``torch_version``, ``created_utc`` and ``git_commit`` are added here.
    crop_scale, min_crop_px, rgb_mean, rgb_std, depth_norm
        Runtime constants recorded in the manifest (docs/ARCHITECTURE.md).
    run_dir : path, optional
        The run folder that absolute paths in ``provenance`` are made relative to (default: the
        working directory); no absolute path reaches the manifest or the graphs' metadata.
    x_axes : mapping, optional
        Category name -> where the runtime takes its x axis from (``X_AXIS_SOURCES``); categories
        not named take the network's. Default ``DEFAULT_X_AXES``.
    rest_weights : mapping, optional
        Category name -> how far an upright instance's centre moves toward resting on its support
        plane, in [0, 1] (docs/SPEC.md §2.7); categories not named take ``DEFAULT_REST_WEIGHT``.
        Default ``DEFAULT_REST_WEIGHTS``.

    Returns
    -------
    Path
        The manifest's path.
    """
    size_multiple = getattr(stage1_module, "size_multiple", 1)
    if isinstance(patch_size, bool) or not isinstance(patch_size, int) or patch_size < 1:
        raise InputError("patch_size", f"must be a positive integer, got {patch_size!r}")
    if patch_size % size_multiple:
        raise InputError("patch_size", f"{patch_size} is not a multiple of the stage-1 nets' {size_multiple}")
    if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 1:
        raise InputError("num_points", f"must be a positive integer, got {num_points!r}")
    if not (math.isfinite(crop_scale) and crop_scale > 0):
        raise InputError("crop_scale", f"must be finite and > 0, got {crop_scale}")
    if not isinstance(min_crop_px, int) or min_crop_px < 1:
        raise InputError("min_crop_px", f"must be a positive integer, got {min_crop_px!r}")
    missing = [k for k in PROVENANCE_REQUIRED if k not in provenance]
    if missing:
        raise InputError("provenance", f"missing keys {missing}")

    facts = {
        "format_version": FORMAT_VERSION,
        "patch_size": patch_size,
        "num_points": num_points,
        "crop_scale": float(crop_scale),
        "min_crop_px": min_crop_px,
        "rgb_mean": _finite_floats("rgb_mean", rgb_mean, 3),
        "rgb_std": _finite_floats("rgb_std", rgb_std, 3, positive=True),
        "depth_norm": _check_depth_norm(depth_norm),
        "point_features": list(POINT_FEATURES),
        "categories": _category_table(mean_sizes, x_axes, rest_weights),
        "provenance": {
            **portable_provenance(dict(provenance), Path.cwd() if run_dir is None else Path(run_dir)),
            "torch_version": torch.__version__.split("+")[0],
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "git_commit": _git_commit(),
        },
    }
    facts_json = json.dumps(facts, sort_keys=True)
    p, c = patch_size, len(CATEGORIES)
    contracts = {
        "stage1": {
            "inputs": {"rgb": [-1, 3, p, p], "depth": [-1, 1, p, p]},
            "outputs": {"depth_out": [-1, 1, p, p], "normals": [-1, 3, p, p]},
        },
        "stage2": {
            "inputs": {"points": [-1, -1, NUM_POINT_FEATURES], "xyz": [-1, -1, 3], "category": [-1, c]},
            "outputs": {"t_res": [-1, 3], "z_axis": [-1, 3], "z_conf": [-1, 1],
                        "x_axis": [-1, 3], "x_conf": [-1, 1], "s_res": [-1, 3]},
        },
    }
    gen = torch.Generator().manual_seed(0)
    b = EXAMPLE_BATCH
    examples = {
        "stage1": (torch.randn(b, 3, p, p, generator=gen), torch.rand(b, 1, p, p, generator=gen)),
        "stage2": (
            torch.randn(b, num_points, NUM_POINT_FEATURES, generator=gen),
            torch.randn(b, num_points, 3, generator=gen),
            torch.eye(c)[:b],
        ),
    }
    batch = torch.export.Dim("batch", min=1)
    points = torch.export.Dim("num_points", min=1)
    dynamic = {
        "stage1": {"rgb": {0: batch}, "depth": {0: batch}},
        "stage2": {"points": {0: batch, 1: points}, "xyz": {0: batch, 1: points}, "category": {0: batch}},
    }
    names = {"stage1": (STAGE1_INPUTS, STAGE1_OUTPUTS), "stage2": (STAGE2_INPUTS, STAGE2_OUTPUTS)}
    modules = {"stage1": stage1_module, "stage2": stage2_module}

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-export-", dir=out_dir.parent))
    try:
        manifest = dict(facts)
        for stage, module in modules.items():
            was_training = module.training
            module.eval()
            try:
                path = tmp / f"{stage}.onnx"
                _export_graph(module, examples[stage], names[stage], dynamic[stage], path)
            finally:
                module.train(was_training)
            manifest[stage] = _stamp(path, stage, facts_json, contracts[stage])
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        out_dir.mkdir(exist_ok=True)
        for name in ("stage1.onnx", "stage2.onnx", "manifest.json"):
            os.replace(tmp / name, out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir / "manifest.json"


def save_checkpoint(
    path: str | os.PathLike, net: nn.Module, stage: str, provenance: Mapping[str, object]
) -> None:
    """Save a trained net so that ``load_checkpoint`` (and the export CLI) can rebuild it.

    The file holds ``format``, ``config`` (the net's constructor arguments), ``state_dict`` and
    ``provenance`` (should hold ``data_seed``, ``data`` and the training ``command``).
    """
    if stage not in CHECKPOINT_FORMATS:
        raise InputError("stage", f"must be one of {sorted(CHECKPOINT_FORMATS)}, got {stage!r}")
    torch.save(
        {"format": CHECKPOINT_FORMATS[stage], "config": net.config, "state_dict": net.state_dict(),
         "provenance": dict(provenance)},
        path,
    )


def load_checkpoint(path: str | os.PathLike, stage: str) -> tuple[nn.Module, dict]:
    """Rebuild a net saved by ``save_checkpoint``; returns (net, its training provenance)."""
    if stage not in CHECKPOINT_FORMATS:
        raise InputError("stage", f"must be one of {sorted(CHECKPOINT_FORMATS)}, got {stage!r}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as exc:
        raise ModelError(path, f"cannot read checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMATS[stage]:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        expected = CHECKPOINT_FORMATS[stage]
        raise ModelError(path, f"not a {stage} checkpoint (format {found!r}, expected {expected!r})")
    try:
        net = _BUILDERS[stage](ckpt["config"])
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, RuntimeError, InputError) as exc:
        raise ModelError(path, f"checkpoint does not rebuild a {stage} net: {exc}") from exc
    return net, dict(ckpt.get("provenance", {}))


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m export.to_onnx", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="model folder to write")
    parser.add_argument("--patch-size", type=int, default=128)
    parser.add_argument("--num-points", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0, help="initialisation seed of untrained nets")
    parser.add_argument("--checkpoint-stage1", type=Path)
    parser.add_argument("--checkpoint-stage2", type=Path)
    parser.add_argument("--run-dir", type=Path, help="run folder that provenance paths are made relative to "
                                                     "(default: the working directory)")
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument("--dataset", type=Path, help="dataset root: mean sizes from its meshes")
    sizes.add_argument("--mean-sizes", type=Path, help='JSON file {"bottle": [sx, sy, sz], ...} (m)')
    sizes.add_argument("--from-models", type=Path, metavar="DIR",
                       help="export DIR's own weights again (read from its graphs), keeping its manifest's "
                            "constants and provenance")
    parser.add_argument("--x-axes", type=json.loads, default=None, metavar="JSON",
                        help='where each category\'s x axis comes from, e.g. \'{"container": "network"}\' '
                             f"(default {json.dumps(DEFAULT_X_AXES)}; unnamed categories: network)")
    parser.add_argument("--rest-weights", type=json.loads, default=None, metavar="JSON",
                        help="how far each category's upright centre moves toward its support plane, 0-1, e.g. "
                             f"'{{\"bottle\": 0.5}}' (default {json.dumps(DEFAULT_REST_WEIGHTS)}; unnamed "
                             f"categories: {DEFAULT_REST_WEIGHT})")
    args = parser.parse_args(argv)
    if args.rest_weights is None:
        args.rest_weights = dict(DEFAULT_REST_WEIGHTS)
    elif not isinstance(args.rest_weights, dict):
        parser.error("--rest-weights must be a JSON object category -> number in [0, 1]")
    if args.x_axes is None:
        args.x_axes = dict(DEFAULT_X_AXES)
    elif not isinstance(args.x_axes, dict):
        parser.error("--x-axes must be a JSON object category -> network | footprint")
    if args.dataset is None and args.mean_sizes is None and args.from_models is None:
        parser.error("one of --dataset, --mean-sizes, --from-models is required")
    if (args.checkpoint_stage1 is None) != (args.checkpoint_stage2 is None):
        parser.error("give both --checkpoint-stage1 and --checkpoint-stage2, or neither")
    if args.from_models is not None and args.checkpoint_stage1 is not None:
        parser.error("--from-models takes the weights from its graphs: no checkpoints")
    return args


def reexport(args: argparse.Namespace, command: str) -> Path:
    """``--from-models``: the folder's weights, rebuilt from its graphs, through this forward pass."""
    from export.nets.from_onnx import nets_from_onnx
    from transnet_infer.models import load_manifest

    m = load_manifest(args.from_models)
    stage1, stage2 = nets_from_onnx(args.from_models)
    # export_models adds torch_version, created_utc and git_commit afresh: the training export's
    # commit is kept under its own name (from the first re-export on, it is already there).
    old = {k: v for k, v in m.provenance.items() if k not in ("torch_version", "created_utc", "git_commit")}
    trained_commit = m.provenance.get("trained_export_commit", m.provenance.get("git_commit"))
    provenance = {**old, "trained_export_commit": trained_commit,
                  "reexport_command": command, "command": m.provenance.get("command", "unrecorded")}
    return export_models(
        args.out, stage1, stage2, patch_size=m.patch_size, num_points=m.num_points,
        mean_sizes={c.name: list(c.mean_size) for c in m.categories}, provenance=provenance,
        crop_scale=m.crop_scale, min_crop_px=m.min_crop_px, rgb_mean=m.rgb_mean, rgb_std=m.rgb_std,
        depth_norm=m.raw["depth_norm"], run_dir=args.run_dir, x_axes=args.x_axes,
        rest_weights=args.rest_weights,
    )


def _mean_sizes(args: argparse.Namespace) -> tuple[dict[str, list[float]], str]:
    if args.dataset is not None:
        from transnet_infer.io import category_mean_sizes

        sizes = category_mean_sizes(args.dataset)
        return {k: [float(x) for x in v] for k, v in sizes.items()}, f"meshes of {args.dataset}"
    try:
        sizes = json.loads(args.mean_sizes.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError("--mean-sizes", f"cannot read {args.mean_sizes}: {exc}") from exc
    if not isinstance(sizes, dict):
        raise InputError("--mean-sizes", f"{args.mean_sizes} must hold a JSON object name -> [sx, sy, sz]")
    return sizes, f"file {args.mean_sizes}"


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse_args(argv)
    command = shlex.join(["python", "-m", "export.to_onnx", *argv])
    try:
        if args.from_models is not None:
            print(f"wrote {reexport(args, command)}")
            return 0
        mean_sizes, sizes_from = _mean_sizes(args)
        if args.checkpoint_stage1 is None:
            torch.manual_seed(args.seed)
            stage1, stage2 = Stage1Net(DepthNet(), NormalNet()), PointformerNet()
            provenance = {
                "trained": False, "data_seed": None, "init_seed": args.seed,
                "data": f"none (untrained); mean sizes from {sizes_from}", "command": command,
            }
        else:
            stage1, train1 = load_checkpoint(args.checkpoint_stage1, "stage1")
            stage2, train2 = load_checkpoint(args.checkpoint_stage2, "stage2")
            seed1, seed2 = train1.get("data_seed"), train2.get("data_seed")
            if seed1 != seed2:
                raise InputError("--checkpoint-stage2", f"data_seed {seed2!r} is not stage 1's {seed1!r}")
            provenance = {
                "trained": True, "data_seed": seed1,
                "data": f"{train1.get('data', 'unrecorded')}; mean sizes from {sizes_from}",
                "command": command, "stage2_embedding": stage2.embedding,
                "training": {"stage1": train1, "stage2": train2},
            }
        manifest = export_models(
            args.out, stage1, stage2, patch_size=args.patch_size, num_points=args.num_points,
            mean_sizes=mean_sizes, provenance=provenance, run_dir=args.run_dir, x_axes=args.x_axes,
            rest_weights=args.rest_weights,
        )
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {manifest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
