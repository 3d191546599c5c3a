"""Estimates from a capture saved by an Intel RealSense (or any RGB-D camera), read from files.

    python examples/realsense_capture.py --color color.png --depth depth.png --intrinsics intr.json \
        --mask water_cup=cup_mask.png --mask bottle=bottle_mask.png [--vis out.png] [--models DIR]

- ``--color``: the colour frame, 8-bit PNG.
- ``--depth``: the depth frame aligned to colour (``rs.align(rs.stream.color)``), 16-bit PNG of
  raw z16 units.
- ``--intrinsics``: JSON of the colour stream's intrinsics, either ``{"K": [[...], [...], [...]]}``
  or the fields of ``rs.intrinsics`` (``{"fx", "fy", "ppx", "ppy"}``); an optional
  ``"depth_scale"`` (``depth_sensor.get_depth_scale()``, metres per unit) sets the depth unit,
  else ``--depth-unit`` (default 0.001: millimetres, the D400 default). Or the four numbers
  themselves: ``--intrinsics FX,FY,PPX,PPY``.
- ``--mask CATEGORY=PNG``: one per instance, nonzero pixels = the instance (from any
  segmentation model); ``CATEGORY=PNG:VALUE`` takes the pixels equal to VALUE of a label image
  instead. Instances are numbered 0, 1, ... in the order given.

On the bundled example (the README runs this)::

    S=examples/synthetic_scene/test/scene_00000
    python examples/realsense_capture.py --color $S/000000-color.png --depth $S/000000-depth.png \
        --intrinsics 601.3,601.3,334.7,248 --mask bowl=$S/000000-label.png:5 --mask bottle=$S/000000-label.png:3

Prints one line per instance and a JSON object in the predictions.jsonl form (docs/SPEC.md §4.2). No
pyrealsense2 import: the camera's files are enough.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from transnet_infer import Estimator, InputError, TransNetError
from transnet_infer.io import images as imageio


def intrinsics_from_json(path: str) -> tuple[np.ndarray, float | None]:
    """K (3 x 3) and the depth scale (metres per unit, or None) of an intrinsics JSON file, or of
    the text ``FX,FY,PPX,PPY``."""
    numbers = path.split(",")
    if len(numbers) == 4:
        try:
            fx, fy, ppx, ppy = (float(n) for n in numbers)
        except ValueError:
            raise InputError("--intrinsics", f"expected FX,FY,PPX,PPY (numbers) or a JSON file, got {path!r}") from None
        return np.array([[fx, 0.0, ppx], [0.0, fy, ppy], [0.0, 0.0, 1.0]]), None
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if "K" in data:
        K = np.array(data["K"], dtype=np.float64)
    elif all(k in data for k in ("fx", "fy", "ppx", "ppy")):
        # rs.intrinsics: ppx/ppy is the principal point in pixels with integer pixel centres, as in docs/SPEC.md §1.1.
        K = np.array([[data["fx"], 0.0, data["ppx"]], [0.0, data["fy"], data["ppy"]], [0.0, 0.0, 1.0]])
    else:
        raise InputError("--intrinsics", f"{path} needs 'K' or the rs.intrinsics fields fx, fy, ppx, ppy")
    scale = data.get("depth_scale")
    return K, (float(scale) if scale is not None else None)


def parse_mask_option(text: str) -> tuple[str, str, int | None]:
    """(category, PNG path, label value or None for "any nonzero pixel") of a --mask option."""
    category, sep, path = text.partition("=")
    if not sep or not category or not path:
        raise InputError("--mask", f"expected CATEGORY=PNG or CATEGORY=PNG:VALUE, got {text!r}")
    head, colon, value = path.rpartition(":")
    if colon and value.isdigit():
        return category, head, int(value)
    return category, path, None


def read_mask(path: str, value: int | None) -> np.ndarray:
    label = imageio.read_label(path)
    return label > 0 if value is None else label == value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--color", required=True)
    parser.add_argument("--depth", required=True)
    parser.add_argument("--intrinsics", required=True)
    parser.add_argument("--mask", action="append", required=True, metavar="CATEGORY=PNG[:VALUE]")
    parser.add_argument("--depth-unit", type=float, default=0.001, help="metres per depth unit (default 0.001)")
    parser.add_argument("--vis", help="write the image with boxes and axes here")
    parser.add_argument("--models", help="model folder (default: the bundled models)")
    args = parser.parse_args(argv)
    try:
        K, scale = intrinsics_from_json(args.intrinsics)
        rgb = imageio.read_color(args.color)
        raw = imageio.read_depth_raw(args.depth)
        masks = [parse_mask_option(m) for m in args.mask]
        stack = np.stack([read_mask(path, value) for _, path, value in masks])
        estimator = Estimator(args.models)
        result = estimator.estimate(rgb, raw, K, stack, [c for c, _, _ in masks],
                                    depth_unit=scale if scale is not None else args.depth_unit)
    except (TransNetError, OSError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for inst in result.instances:
        print(f"#{inst.object_id} {inst.category} ({masks[inst.object_id][1]}): t = {np.round(inst.t, 3).tolist()} m, "
              f"size = {np.round(inst.size, 3).tolist()} m")
    for skip in result.skipped:
        print(f"#{skip.object_id} {skip.category}: not estimated ({skip.reason})")
    print(json.dumps(result.to_dict(frame=args.color)))
    if args.vis:
        from transnet_infer.draw import draw_estimates

        imageio.write_color(args.vis, draw_estimates(rgb, K, result.instances))
    return 0


if __name__ == "__main__":
    sys.exit(main())
