"""Command line: ``python -m export.synth --out DIR --scenes S --frames F --seed K [--profile P] ...``.

A profile (export/synth/profiles.py) sets resolution, samples, instance counts, cameras and scene
variety; any option given on the command line overrides the profile's value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from export.synth.generate import CLEARPOSE_K, CLEARPOSE_SIZE, SynthConfig, generate_dataset, scaled_intrinsics
from export.synth.profiles import PROFILES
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
    p.add_argument("--profile", choices=sorted(PROFILES), default="legacy",
                   help="dataset kind: legacy (320x240, fixed ClearPose K), accuracy (640x480 training "
                        "distribution), novel (848x480 second test set unlike accuracy)")
    p.add_argument("--width", type=int, default=None, help="(profile: legacy 320, accuracy 640, novel 848)")
    p.add_argument("--height", type=int, default=None, help="(profile: legacy 240, accuracy 480, novel 480)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel of the colour image (of object "
                   "windows with a background setting; profile: 24 legacy, 36 otherwise)")
    p.add_argument("--background", type=int, nargs=2, metavar=("SCALE", "SPP"), default=None,
                   help="render the frame outside object windows at 1/SCALE resolution and SPP samples "
                        "(profile: accuracy and novel 2 8)")
    p.add_argument("--no-background", action="store_true", help="render every frame whole at --spp")
    p.add_argument("--max-depth", type=int, default=12, help="path length limit (glass needs many bounces)")
    p.add_argument("--workers", type=int, default=2, help="processes (Mitsuba threads = cores // workers)")
    p.add_argument("--train-instances", type=int, default=None,
                   help="training instances per category (profile: legacy 20, accuracy 60, novel 1)")
    p.add_argument("--test-instances", type=int, default=None,
                   help="held-out instances per category (profile: legacy 5, accuracy 10, novel 12)")
    p.add_argument("--K", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None,
                   help=f"one K for every frame at --width x --height (legacy default: ClearPose's {CLEARPOSE_K} at "
                        f"{CLEARPOSE_SIZE[0]}x{CLEARPOSE_SIZE[1]}, rescaled; other profiles draw K per frame)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    prof = PROFILES[a.profile]
    width, height = a.width or prof.width, a.height or prof.height
    if a.K is not None:
        K = tuple(scaled_intrinsics(width, height, *a.K, base=(width, height)).ravel())
    elif a.profile == "legacy":
        K = tuple(scaled_intrinsics(width, height).ravel())
    else:
        K = None
    background = None if a.no_background else (tuple(a.background) if a.background else prof.background)
    cfg = SynthConfig(seed=a.seed, width=width, height=height, K=K, spp=a.spp or prof.spp, frames=a.frames,
                      train_instances=a.train_instances or prof.train_instances,
                      test_instances=a.test_instances or prof.test_instances, max_depth=a.max_depth,
                      background=background, universe=prof.universe, profile=a.profile, variety=prof.variety)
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
