"""``python -m export.train {data,stage1,stage2,export,validate,eval,report,all} --run-dir DIR [settings]``.

Settings given once are stored in ``DIR/config.json`` and reused by later invocations; give one
again only to change it (a training already begun refuses changed settings). Exit status: 0 when
the step finished, 75 when it stopped early (time budget, signal, --max-steps) with its state
saved: rerun the same command to continue; 1 on an error.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import fields

from export.nets import STAGE2_NETS
from export.train.loop import PRECISIONS, Budget
from export.train.recipe import DEFAULT_RUN_DIR, STEPS, RecipeConfig, open_run, run_step
from export.train.stage2 import FEATURE_SETS, INPUT_NORMS, STAGE2_INPUTS
from transnet_infer.errors import TransNetError

EXIT_STOPPED = 75  # EX_TEMPFAIL: try again later

_HELP = {
    "data_root": "existing ClearPose-layout root (default: generate into RUN/data with export.synth)",
    "train_sets": "comma-separated set folders of the training split (default: the root's splits.json)",
    "test_sets": "comma-separated set folders of the test split (default: the root's splits.json)",
    "scenes": "generated training scenes", "test_scenes": "generated test scenes",
    "frames": "views per generated scene", "workers": "export.synth processes",
    "augment": "augmentations on (1) or off (0)", "depth_dropout": "probability of extra raw-depth holes",
    "stage2_views": "augmented crops per training instance precomputed for stage 2",
    "features": f"stage-2 point features: {', '.join(FEATURE_SETS)}",
    "embedding": "stage-2 point embedding: the Pointformer or a 3D-GCN (the paper's Table 2)",
    "stage2_net": 'arguments of the embedding\'s net (PointformerNet or GCN3DNet) as JSON, e.g. \'{"dim": 64}\'',
    "stage1_init": "model folder (ONNX) or stage1.pt to fine-tune both stage-1 nets from (default: fresh weights)",
    "stage2_init": "stage2.pt of an earlier run to fine-tune from (default: fresh weights)",
    "stage2_inputs": "what stage 2 trains on: stage 1's depth and normals, or the ground truth (the paper's Table 6)",
    "stage2_input_norm": "point features as the graph gets them (none) or normalised per instance in the graph",
    "depth_smooth_weight": ("weight of the depth loss's shape term (1 - cos between the normals of the "
                            "predicted and the true depth) against its MSE in m^2"),
    "depth_relief_weight": ("weight of the depth loss's relief term (its MSE once each instance's mean error "
                            "is taken out: the shape within the mask) against the MSE; 0: off"),
    "normals_object_weight": "weight of the instance's own pixels in the normal loss (1: every patch pixel alike)",
    "stage2_oversample": ("times each instance of a category is seen per stage-2 epoch, as JSON, "
                          'e.g. \'{"tableware": 3}\''),
    "val_objects": ("training shapes per category held out as the validation split; stage 2 keeps the "
                    "checkpoint that scores best on it (0: no split, the last step's weights)"),
    "handle_categories": "comma-separated categories whose x the handle graph reads (empty: no handle graph)",
    "handle_meshes": "procedural meshes per category the handle net's masks are drawn from",
    "handle_views": "views of each of those meshes", "handle_epochs": "epochs of the handle net",
    "handle_batch": "batch of the handle net",
    "precision": "forward passes of every training: fp32, or bf16 autocast with fp32 master weights",
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m export.train", description=__doc__.split("\n")[0],
                                epilog="Defaults of every setting: docs/TRAINING.md.")
    p.add_argument("step", choices=STEPS)
    p.add_argument("--run-dir", default=str(DEFAULT_RUN_DIR), help=f"run folder (default {DEFAULT_RUN_DIR})")
    p.add_argument("--max-minutes", type=float, default=None, help="stop cleanly (state saved) within this time")
    p.add_argument("--max-steps", type=int, default=None, help="stop a training after this many steps (smoke tests)")
    p.add_argument("--net", choices=("depth", "normals"), action="append", default=None,
                   help="stage1 step: train only this net (repeatable); two processes can train both side by side")
    defaults = RecipeConfig()
    for f in fields(RecipeConfig):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        help_text = f"{_HELP.get(f.name, f.name.replace('_', ' '))} (default {default!r})"
        if f.name in ("train_sets", "test_sets", "handle_categories"):
            p.add_argument(flag, type=lambda s: tuple(x for x in s.split(",") if x), default=None, help=help_text)
        elif f.name in ("stage2_net", "stage2_oversample"):
            p.add_argument(flag, type=json.loads, default=None, help=help_text)
        elif f.name == "features":
            p.add_argument(flag, choices=tuple(FEATURE_SETS), default=None, help=help_text)
        elif f.name == "embedding":
            p.add_argument(flag, choices=tuple(STAGE2_NETS), default=None, help=help_text)
        elif f.name == "stage2_inputs":
            p.add_argument(flag, choices=STAGE2_INPUTS, default=None, help=help_text)
        elif f.name == "stage2_input_norm":
            p.add_argument(flag, choices=INPUT_NORMS, default=None, help=help_text)
        elif f.name == "precision":
            p.add_argument(flag, choices=PRECISIONS, default=None, help=help_text)
        elif f.name == "augment":
            p.add_argument(flag, type=lambda s: bool(int(s)), default=None, help=help_text)
        elif f.name in ("data_root", "stage1_init", "stage2_init"):
            p.add_argument(flag, type=str, default=None, help=help_text)
        elif f.name in ("depth_width", "normals_width"):
            p.add_argument(flag, type=int, default=None, help=help_text)
        else:
            p.add_argument(flag, type=type(default), default=None, help=help_text)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    overrides = {f.name: getattr(args, f.name) for f in fields(RecipeConfig) if getattr(args, f.name) is not None}
    command = shlex.join(["python", "-m", "export.train", *argv])
    try:
        run = open_run(args.run_dir, overrides, command)
        finished = run_step(args.step, run, Budget(args.max_minutes), args.max_steps,
                            tuple(args.net) if args.net else None)
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0 if finished else EXIT_STOPPED


if __name__ == "__main__":
    sys.exit(main())
