"""``transnet-infer predict``: the command line of a batch run (transnet_infer.batch, docs/CLI.md)."""

from __future__ import annotations

import argparse
import sys

from ..batch.options import DEFAULT_BATCH_SIZE, PredictOptions, RayOptions
from ..batch.run import run_predict


def _ray_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> RayOptions | None:
    """The RayOptions of ``predict --engine ray`` (None for the local engine); usage errors exit 2."""
    ray_only = [name for name, value in (("--address", args.address), ("--actors", args.actors),
                                         ("--batch-size", args.batch_size)) if value is not None]
    if args.engine != "ray":
        if ray_only:
            parser.error(f"{', '.join(ray_only)}: only with --engine ray")
        return None
    if args.workers != 1:
        parser.error("--workers: the local engine's; with --engine ray use --actors")
    return RayOptions(address=args.address, actors=args.actors,
                      batch_size=args.batch_size if args.batch_size is not None else DEFAULT_BATCH_SIZE)


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run ``predict`` with parsed arguments; returns the exit status."""
    return run_predict(PredictOptions(
        input=args.input, out=args.out, vis=args.vis, bop=args.bop, bop_method=args.bop_method,
        bop_dataset=args.bop_dataset, overwrite=args.overwrite,
        fail_fast=args.fail_fast, models=args.models, providers=args.providers, threads=args.threads,
        num_points=args.num_points, seed=args.seed, precision=args.precision, backend=args.backend,
        workers=args.workers,
        progress=sys.stdout.isatty() and not args.no_progress, ray=_ray_options(parser, args),
    ))
