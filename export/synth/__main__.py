"""Command line: ``python -m export.synth --out DIR --scenes S --frames F --seed K ...``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from export.synth.generate import CLEARPOSE_K, CLEARPOSE_SIZE, SynthConfig, generate_dataset, scaled_intrinsics
from transnet_infer.errors import TransNetError


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m export.synth", description=(
        "Render physically based synthetic transparent-object RGB-D data in the ClearPose layout."))
    p.add_argument("--out", type=Path, required=True, help="dataset root (created; re-running resumes)")
    p.add_argument("--scenes", type=int, required=True, help="scenes of the train split (or of --split)")
    p.add_argument("--test-scenes", type=int, default=None,
                   help="scenes of the test split with --split both (default: scenes // 4, at least 1)")
    p.add_argument("--frames", type=int, default=4, help="camera views per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", choices=("train", "test", "both"), default="train")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--spp", type=int, default=24, help="samples per pixel of the colour image")
    p.add_argument("--max-depth", type=int, default=12, help="path length limit (glass needs many bounces)")
    p.add_argument("--workers", type=int, default=2, help="processes (Mitsuba threads = cores // workers)")
    p.add_argument("--train-instances", type=int, default=20, help="training instances per category")
    p.add_argument("--test-instances", type=int, default=5, help="held-out instances per category")
    p.add_argument("--K", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None,
                   help=f"intrinsics at --width x --height (default: ClearPose's {CLEARPOSE_K} at "
                        f"{CLEARPOSE_SIZE[0]}x{CLEARPOSE_SIZE[1]}, rescaled)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    if a.K is None:
        K = scaled_intrinsics(a.width, a.height)
    else:
        K = scaled_intrinsics(a.width, a.height, *a.K, base=(a.width, a.height))
    cfg = SynthConfig(seed=a.seed, width=a.width, height=a.height, K=tuple(K.ravel()), spp=a.spp,
                      frames=a.frames, train_instances=a.train_instances, test_instances=a.test_instances,
                      max_depth=a.max_depth)
    if a.split == "both":
        scenes = {"train": a.scenes, "test": a.test_scenes if a.test_scenes is not None else max(1, a.scenes // 4)}
    else:
        scenes = {a.split: a.scenes}
    try:
        stats = generate_dataset(a.out, cfg, scenes, workers=a.workers, progress=not a.no_progress)
    except TransNetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"rendered {stats['frames']} frames in {stats['seconds']:.1f} s "
          f"({stats['frames_per_minute']:.2f} frames/min) into {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
