"""Training-step time of the three nets in fp32 and in bf16 autocast (export.train.loop.Bf16Forward).

One step is what ``run_loop`` does: forward (through ``Bf16Forward`` for bf16), the recipe's loss,
backward, AdamW. Inputs are random tensors of the recipe's shapes (the step's cost does not depend
on their values); the two precisions alternate step by step, so that a change of machine load
touches both alike. Prints medians and the fp32 / bf16 ratio; ``--json OUT`` keeps every time.

    python benchmarks/train_step.py --threads 2 --steps 20
    python benchmarks/train_step.py --threads 2 --case stage2 --case stage2-gcn   # the two embeddings
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from export.losses import Stage2Prediction, Stage2Target, depth_loss, normal_loss, stage2_loss  # noqa: E402
from export.nets import STAGE2_NETS, DepthNet, NormalNet  # noqa: E402
from export.train.loop import Bf16Forward  # noqa: E402
from transnet_infer.categories import CATEGORIES  # noqa: E402


def _depth_case(batch: int, patch: int):
    net = DepthNet()
    g = torch.Generator().manual_seed(0)
    rgb, depth = torch.randn(batch, 3, patch, patch, generator=g), torch.rand(batch, 1, patch, patch, generator=g)
    true = torch.rand(batch, 1, patch, patch, generator=g) + 0.5
    dirs = torch.nn.functional.normalize(torch.randn(batch, 3, patch, patch, generator=g), dim=1)
    mask = torch.ones(batch, 1, patch, patch, dtype=torch.bool)

    def loss(model):
        return depth_loss(model(rgb, depth) + 0.5, true, mask, dirs, 1e-3)[0]

    return net, loss


def _normals_case(batch: int, patch: int):
    net = NormalNet()
    g = torch.Generator().manual_seed(1)
    rgb = torch.randn(batch, 3, patch, patch, generator=g)
    true = torch.nn.functional.normalize(torch.randn(batch, 3, patch, patch, generator=g), dim=1)
    mask = torch.ones(batch, 1, patch, patch, dtype=torch.bool)

    def loss(model):
        return normal_loss(model(rgb), true, mask)[0]

    return net, loss


def _stage2_case(batch: int, points: int, embedding: str = "pointformer"):
    net = STAGE2_NETS[embedding]()
    g = torch.Generator().manual_seed(2)
    feats, xyz = torch.randn(batch, points, 10, generator=g), 0.05 * torch.randn(batch, points, 3, generator=g)
    cats = torch.randint(len(CATEGORIES), (batch,), generator=g)
    onehot = torch.nn.functional.one_hot(cats, len(CATEGORIES)).float()
    R = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g))[0]
    R = R * torch.linalg.det(R)[:, None, None].sign()
    target = Stage2Target(t_res=0.01 * torch.randn(batch, 3, generator=g), z_axis=R[:, :, 2], x_axis=R[:, :, 0],
                          s_res=0.01 * torch.randn(batch, 3, generator=g), category_id=cats + 1)

    def loss(model):
        return stage2_loss(Stage2Prediction(*model(feats, xyz, onehot)), target)[0]

    return net, loss


# key: (table label, case)
CASES = {"depth": ("depth net (B 8, P 128)", lambda: _depth_case(8, 128)),
         "normals": ("normal net (B 8, P 128)", lambda: _normals_case(8, 128)),
         "stage2": ("stage 2 (B 16, N 512)", lambda: _stage2_case(16, 512)),
         "stage2-gcn": ("stage 2 3D-GCN (B 16, N 512)", lambda: _stage2_case(16, 512, "gcn"))}


def _step(model: torch.nn.Module, forward: torch.nn.Module, loss_fn, optimizer) -> float:
    t0 = time.perf_counter()
    model.train()
    loss = loss_fn(forward)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return time.perf_counter() - t0


def measure(name: str, steps: int, warmup: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    runs = {}
    for precision in times:
        net, loss_fn = CASES[name][1]()
        forward = Bf16Forward(net) if precision == "bf16" else net
        runs[precision] = (net, forward, loss_fn, torch.optim.AdamW(net.parameters(), lr=1e-4))
    for i in range(warmup + steps):
        for precision, run in runs.items():
            dt = _step(*run)
            if i >= warmup:
                times[precision].append(dt)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--steps", type=int, default=15, help="timed steps per precision and net")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--json", type=Path, help="write every time to this file")
    p.add_argument("--case", choices=tuple(CASES), action="append", help="only this net (repeatable; default all)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.steps} steps, "
          f"bf16 supported by this CPU's oneDNN: {torch.backends.mkldnn.is_available()}")
    print(f"| {'net':<28} | {'fp32 (s)':>9} | {'bf16 (s)':>9} | {'fp32 / bf16':>11} |")
    print(f"|{'-' * 30}|{'-' * 10}:|{'-' * 10}:|{'-' * 12}:|")
    results = {}
    for name in args.case or CASES:
        times = measure(name, args.steps, args.warmup)
        fp32, bf16 = statistics.median(times["fp32"]), statistics.median(times["bf16"])
        label = CASES[name][0]
        results[label] = times
        print(f"| {label:<28} | {fp32:>9.3f} | {bf16:>9.3f} | {fp32 / bf16:>10.2f}x |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
