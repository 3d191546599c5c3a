"""Embed the Estimator in an application loop: one Estimator, many frames, errors handled per frame.

    python examples/embed_estimator.py INPUT [--models DIR] [--threads N]

INPUT is what ``transnet-infer predict`` reads (docs/CLI.md): a ClearPose-layout dataset, set or
scene (the bundled example, ``examples/synthetic_scene``) or a generic folder (<id>-color.png,
<id>-depth.png, <id>-label.png and camera.json / <id>-meta.json). Any source of frames works the
same way: give ``estimate`` an RGB image, a depth image with its unit, K, the instance masks and
their categories.
"""

from __future__ import annotations

import argparse
import sys
import time

from transnet_infer import Estimator, TransNetError
from transnet_infer.io.sources import InputSource


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("input", metavar="INPUT", help="a ClearPose-layout dataset, set or scene, or a generic folder")
    parser.add_argument("--models", help="model folder (default: the bundled models)")
    parser.add_argument("--threads", type=int, help="onnxruntime threads (default: all cores)")
    args = parser.parse_args(argv)

    try:
        frames = InputSource(args.input)  # finds the frames; reads none yet
        # Build the Estimator once: loading and checking the graphs is the expensive part.
        estimator = Estimator(args.models, threads=args.threads)
    except TransNetError as exc:  # no such folder, no frames in it, unusable models: nothing to loop over
        print(f"error: {exc}", file=sys.stderr)
        return 2
    failed = 0
    start = time.perf_counter()
    for key in frames.keys():
        try:
            frame = frames.load(key)
            # Depth is already in metres here; raw uint16 depth would go in with depth_unit=...
            result = estimator.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
        except TransNetError as exc:  # a bad frame must not stop the application
            failed += 1
            print(f"{key}: skipped ({exc})", file=sys.stderr)
            continue
        for inst in result.instances:
            x, y, z = inst.t
            sx, sy, sz = inst.size
            print(f"{key} #{inst.object_id} {inst.category}: centre ({x:+.3f}, {y:+.3f}, {z:.3f}) m, "
                  f"size {sx:.3f} x {sy:.3f} x {sz:.3f} m, up axis {inst.R[:, 2].round(3).tolist()}")
        for skip in frame.skipped:  # names of the input that map to no category
            print(f"{key} #{skip['object_id']}: not estimated ({skip['reason']})")
        for skip in result.skipped:  # instances the Estimator could not estimate
            print(f"{key} #{skip.object_id}: not estimated ({skip.reason})")
    seconds = time.perf_counter() - start
    print(f"{len(frames.keys())} frames in {seconds:.2f} s, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
