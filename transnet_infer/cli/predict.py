"""``transnet-infer predict``: the command line of a batch run (``batch.predict_dataset``, docs/CLI.md)."""

from __future__ import annotations

import argparse
import sys

from ..batch.options import DEFAULT_BATCH_SIZE
from ..batch.run import predict_dataset
from ..errors import EXIT_USAGE, InputError


def _check_engine_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Options of the other engine are usage errors (exit 2 with the usage line)."""
    ray_only = [name for name, value in (("--address", args.address), ("--actors", args.actors),
                                         ("--batch-size", args.batch_size)) if value is not None]
    if args.engine != "ray" and ray_only:
        parser.error(f"{', '.join(ray_only)}: only with --engine ray")
    if args.engine == "ray" and args.workers != 1:
        parser.error("--workers: the local engine's; with --engine ray use --actors")


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run ``predict`` with parsed arguments; returns the exit status."""
    _check_engine_options(parser, args)
    ray = {"actors": args.actors, "address": args.address,
           "batch_size": args.batch_size if args.batch_size is not None else DEFAULT_BATCH_SIZE}
    try:
        return predict_dataset(
            args.input, args.out, engine=args.engine, vis=args.vis, bop=args.bop, bop_method=args.bop_method,
            bop_dataset=args.bop_dataset, overwrite=args.overwrite, fail_fast=args.fail_fast, models=args.models,
            providers=args.providers, threads=args.threads, num_points=args.num_points, seed=args.seed,
            upright_within=args.upright_within,
            precision=args.precision, backend=args.backend, workers=args.workers,
            progress=sys.stdout.isatty() and not args.no_progress, **(ray if args.engine == "ray" else {}),
        )
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
