"""The ``transnet-infer`` command: predict, eval, info, check (docs/CLI.md).

Only argparse runs before a command is chosen: ``--help`` and ``--version`` answer without
importing numpy, opencv or onnxruntime. Each command's module is imported when it runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .. import __version__
from ..errors import EXIT_INTERRUPTED
from ..pipeline import DEFAULT_UPRIGHT_WITHIN


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _angle(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees in [0, 90], got {text!r}") from None
    if not 0 <= value <= 90:
        raise argparse.ArgumentTypeError(f"expected degrees in [0, 90], got {value}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _providers(text: str) -> tuple[str, ...]:
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of onnxruntime providers")
    return names


def _model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", type=Path, metavar="DIR",
                        help="model folder (manifest.json + graphs); default: the models shipped with the package")
    parser.add_argument("--providers", type=_providers, metavar="LIST",
                        help="onnxruntime execution providers in order of preference, comma-separated "
                             "(default: CPUExecutionProvider)")


def _estimator_options(parser: argparse.ArgumentParser) -> None:
    _model_options(parser)
    parser.add_argument("--threads", type=_positive_int, metavar="N",
                        help="onnxruntime intra-op threads per process (default: all cores, shared out "
                             "among --workers)")
    parser.add_argument("--num-points", type=_positive_int, metavar="N",
                        help="points sampled per instance (default: the manifest's num_points)")
    parser.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the point sampling (default 0)")
    parser.add_argument("--upright-within", type=_angle, default=DEFAULT_UPRIGHT_WITHIN, metavar="DEG",
                        help="an estimated z within DEG degrees of the normal of the plane the object stands on "
                             f"takes that normal (default {DEFAULT_UPRIGHT_WITHIN:g}; 0: off)")
    _backend_options(parser)


def _backend_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime",
                        help="what runs the graphs; openvino needs the [openvino] extra (default onnxruntime)")
    parser.add_argument("--precision", choices=("fp32", "bf16", "int8"), default="fp32",
                        help="bf16: both graphs in bf16 (--backend openvino, a CPU with AMX or AVX-512 BF16); "
                             "int8: stage 1 through the model folder's quantised stage1_int8 graph "
                             "(docs/PERFORMANCE.md; default fp32)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = argparse.ArgumentParser(
        prog="transnet-infer",
        description="Category-level 6D pose and size of transparent objects from RGB-D frames (TransNet).",
        epilog="Exit status: 0 success, 1 some frame or check failed, 2 usage or setup error, 130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"transnet-infer {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = commands.add_parser("predict", help="estimate every frame of a dataset or folder into predictions.jsonl",
                            description="Estimate every frame of INPUT; write OUT/predictions.jsonl (one line per "
                                        "frame, input order). Re-running resumes: finished frames are kept.")
    p.add_argument("input", type=Path, metavar="INPUT",
                   help="ClearPose-layout root, set or scene, or a generic folder (docs/CLI.md)")
    p.add_argument("-o", "--out", type=Path, required=True, metavar="OUT", help="output folder")
    p.add_argument("--vis", action="store_true", help="also draw boxes and axes: OUT/vis/<frame key>.png")
    p.add_argument("--bop", action="store_true",
                   help="also write OUT/METHOD_DATASET-test.csv (BOP results format) and OUT/bop_scene_ids.json")
    # The defaults of batch/output.py (DEFAULT_BOP_*), written out: importing it would import numpy.
    p.add_argument("--bop-method", default="transnet", metavar="METHOD",
                   help="METHOD of the BOP file name, without '_' (default transnet)")
    p.add_argument("--bop-dataset", default="clearpose", metavar="DATASET",
                   help="DATASET of the BOP file name, without '_' or '-' (default clearpose)")
    p.add_argument("--overwrite", action="store_true", help="start afresh instead of resuming")
    p.add_argument("--fail-fast", action="store_true", help="stop at the first frame that fails")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="processes over frames, each with its own Estimator (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: this machine (--workers); ray: a Ray cluster through Ray Data, needs the 'ray' "
                        "extra (docs/SCALING.md)")
    p.add_argument("--address", metavar="ADDR",
                   help="ray: join this running cluster (ray start --head prints it; 'auto': this node's); "
                        "default: a local Ray runtime for the run")
    p.add_argument("--actors", type=_positive_int, metavar="N",
                   help="ray: actors, each with its own Estimator (default: the cluster's CPUs / --threads)")
    p.add_argument("--batch-size", type=_positive_int, metavar="B", help="ray: frames per Ray task (default 4)")
    _estimator_options(p)

    p = commands.add_parser("eval", help="score predictions against a dataset's ground truth (docs/SPEC.md §5)",
                            description="Score OUT/predictions.jsonl against the ground truth of INPUT "
                                        "(ClearPose layout). A ground-truth instance without a prediction fails.")
    p.add_argument("input", type=Path, metavar="INPUT", help="ClearPose-layout root, set or scene")
    p.add_argument("--pred", type=Path, required=True, metavar="FILE", help="predictions.jsonl")
    p.add_argument("--json", metavar="PATH", help="also write the full report as JSON to PATH ('-': stdout, "
                                                  "and the tables go to stderr)")
    p.add_argument("--plots", type=Path, metavar="DIR",
                   help="write accuracy-vs-threshold curves as PNG into DIR (needs matplotlib: the 'plots' extra)")

    p = commands.add_parser("info", help="versions, model files and hashes, manifest, providers",
                            description="Print versions, the model folder with file hashes, the manifest "
                                        "(summarised) and onnxruntime providers (available and active).")
    _model_options(p)
    _backend_options(p)
    p.add_argument("--json", action="store_true", help="print the same as one JSON object")

    p = commands.add_parser("check", help="run the bundled example scene and verify the answers",
                            description="Run the example scene shipped in examples/ and verify that every frame "
                                        "is estimated, finite, with proper rotations, and near the ground truth.")
    _estimator_options(p)
    p.add_argument("--example", type=Path, metavar="DIR",
                   help="a ClearPose-layout dataset to check instead of the bundled example")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``transnet-infer``; returns the exit status.

    A Ctrl-C that arrives before a command has set up its own handling (while numpy, opencv
    and onnxruntime are being imported, say) exits 130 with one line instead of a traceback.
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.command == "predict":
        from .predict import run

        return run(parser, args)
    if args.command == "eval":
        from .evaluate import run_eval

        return run_eval(args.input, args.pred, json_to=args.json, plots=args.plots)
    if args.command == "info":
        from .info import run_info

        return run_info(args.models, args.providers, as_json=args.json, backend=args.backend,
                        precision=args.precision)
    from .check import run_check

    return run_check(args)
