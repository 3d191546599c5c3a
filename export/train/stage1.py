"""Stage-1 trainings: depth completion (AdamW) and normal estimation (Adam), one net each.

Both read the same augmented patches (``export.train.data.PatchDataset``). The depth net's
output is normalised per patch like its input; it is brought back to metres with the patch's
(lo', hi') before ``depth_loss`` (MSE + smoothness are geometric). After training both nets are
frozen into one ``Stage1Net`` checkpoint (``export.to_onnx.save_checkpoint``).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from export.losses import DEPTH_SMOOTH_WEIGHT, depth_loss, normal_loss
from export.nets import DepthNet, NormalNet, Stage1Net
from export.to_onnx import load_checkpoint, save_checkpoint
from export.train.data import NormConstants, Patch, PatchDataset, stage1_batch
from export.train.loop import (
    DONE_FILE,
    Budget,
    LoopOutcome,
    LoopSpec,
    StopFlag,
    atomic_torch_save,
    atomic_write_json,
    read_json,
    run_loop,
    step_decay,
)
from transnet_infer.errors import InputError, ModelError
from transnet_infer.pipeline import normalize

NETS = ("depth", "normals")
NET_FILE = "net.pt"
NET_FORMAT = "export.train.stage1_net/1"


@dataclass(frozen=True)
class Stage1Settings:
    """Hyperparameters of one stage-1 training (defaults: ``DEFAULTS[net]``).

    Attributes
    ----------
    net : {"depth", "normals"}
    epochs, batch_size : int
    lr : float
        Peak learning rate.
    weight_decay : float
        Decoupled weight decay (AdamW, depth) or 0 (Adam, normals).
    milestones : tuple of float
        Fractions of the total steps where the learning rate is multiplied by ``gamma``.
    gamma : float
    smooth_weight : float
        Depth only: weight of the depth loss's shape term (the paper's 0.001).
    relief_weight : float
        Depth only: weight of the depth loss's relief term (``export.losses.depth_loss``; 0: off).
    object_weight : float
        Normals only: weight of the instance's own pixels in the loss against 1 for the rest of
        the patch (``export.losses.normal_loss``).
    width : int or None
        Net width (None: the net's default).
    seed : int
        Initialisation, item order and augmentation seed.
    checkpoint_every : int
        Steps between checkpoints.
    precision : {"fp32", "bf16"}
        Arithmetic of the forward passes (``export.train.loop.LoopSpec``).
    init : str or None
        Trained weights to fine-tune from: a model folder (its stage-1 graph, read back by
        ``export.nets.from_onnx.stage1_from_onnx``, whatever the folder's stage 2) or a
        ``stage1.pt``; None starts from fresh weights.
        The net then keeps the init's architecture (``width`` must be None or match), and its
        BatchNorms keep their statistics (see :class:`FrozenStatistics`).
    """

    net: str
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    milestones: tuple[float, ...] = (0.5, 0.8)
    gamma: float = 0.2
    smooth_weight: float = DEPTH_SMOOTH_WEIGHT
    relief_weight: float = 0.0
    object_weight: float = 1.0
    width: int | None = None
    seed: int = 0
    checkpoint_every: int = 200
    precision: str = "fp32"
    init: str | None = None

    def __post_init__(self):
        if self.net not in NETS:
            raise InputError("net", f"must be one of {NETS}, got {self.net!r}")
        if self.epochs == 0 and self.init is None:
            raise InputError("epochs", f"0 epochs keeps the init's {self.net} net, but no init was given")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise InputError("lr", f"must be > 0, got {self.lr}")
        if not (np.isfinite(self.object_weight) and self.object_weight > 0):
            raise InputError("object_weight", f"must be finite and > 0, got {self.object_weight}")
        if self.net == "depth" and self.object_weight != 1.0:
            raise InputError("object_weight", "applies to the normal net only")
        if not (np.isfinite(self.smooth_weight) and self.smooth_weight >= 0):
            raise InputError("smooth_weight", f"must be finite and >= 0, got {self.smooth_weight}")
        if self.net == "normals" and self.smooth_weight != DEPTH_SMOOTH_WEIGHT:
            raise InputError("smooth_weight", "applies to the depth net only")
        if not (np.isfinite(self.relief_weight) and self.relief_weight >= 0):
            raise InputError("relief_weight", f"must be finite and >= 0, got {self.relief_weight}")
        if self.net == "normals" and self.relief_weight != 0.0:
            raise InputError("relief_weight", "applies to the depth net only")


DEFAULTS: Mapping[str, Stage1Settings] = {
    "depth": Stage1Settings("depth", weight_decay=1e-2),
    "normals": Stage1Settings("normals", weight_decay=0.0),
}


class FrozenStatistics(nn.Module):
    """A net whose BatchNorms stay in eval mode while the rest trains.

    Fine-tuning starts from weights read back from ONNX graphs, where every BatchNorm was folded
    into its convolution (statistics: mean 0, variance 1 - eps). Batch statistics in train mode
    would re-normalise those folded outputs and break the trained function at the first step;
    kept in eval mode, each BatchNorm is the identity plus its (trained) shift.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def train(self, mode: bool = True) -> FrozenStatistics:
        super().train(mode)
        for m in self.net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()
        return self

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.net(*args)


def _init_net(settings: Stage1Settings) -> nn.Module:
    """The ``settings.net`` part of the stage-1 weights at ``settings.init``."""
    path = Path(settings.init).expanduser()
    try:
        if path.is_dir():
            from export.nets.from_onnx import stage1_from_onnx

            stage1 = stage1_from_onnx(path)
        else:
            stage1 = load_checkpoint(path, "stage1")[0]
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise InputError("init", f"{path}: cannot read stage-1 weights to fine-tune from: {exc}") from exc
    net = stage1.depth_net if settings.net == "depth" else stage1.normal_net
    if settings.width is not None and net.config.get("width") != settings.width:
        raise InputError("init", f"{path} holds a {settings.net} net of width {net.config.get('width')}, "
                                 f"this training asks for width {settings.width}")
    return net


def build_net(settings: Stage1Settings) -> nn.Module:
    """The net to train: fresh weights (``torch.manual_seed(settings.seed)`` first: reproducible),
    or those of ``settings.init`` with frozen BatchNorm statistics."""
    torch.manual_seed(settings.seed)
    if settings.init is not None:
        return FrozenStatistics(_init_net(settings))
    kwargs = {} if settings.width is None else {"width": settings.width}
    return DepthNet(**kwargs) if settings.net == "depth" else NormalNet(**kwargs)


def trained_net(net: nn.Module) -> nn.Module:
    """The DepthNet or NormalNet inside what :func:`build_net` returned."""
    return net.net if isinstance(net, FrozenStatistics) else net


def build_optimizer(net: nn.Module, settings: Stage1Settings, total_steps: int):
    """AdamW (depth, as TransCG) or Adam (normals), with the multi-step decay per step."""
    if settings.net == "depth":
        opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    else:
        opt = torch.optim.Adam(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    schedule = functools.partial(step_decay, total=total_steps, milestones=settings.milestones, gamma=settings.gamma)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, schedule)


def denormalize(out: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Torch form of ``transnet_infer.pipeline.normalize.denormalize_depth`` (differentiable):
    ``lo' + out * (hi' - lo')`` with per-patch (B,) constants, out (B, 1, P, P)."""
    lo = lo.to(out.dtype).view(-1, 1, 1, 1)
    hi = hi.to(out.dtype).view(-1, 1, 1, 1)
    return lo + out * (hi - lo)


def depth_step_loss(net: nn.Module, batch: Mapping[str, torch.Tensor], smooth_weight: float,
                    relief_weight: float = 0.0):
    """``depth_loss`` of the depth net on one batch of ``stage1_batch``."""
    pred = denormalize(net(batch["rgb"], batch["depth"]), batch["lo"], batch["hi"])
    return depth_loss(pred, batch["depth_true"], batch["depth_mask"], batch["pix_dirs"], smooth_weight,
                      relief_weight)


def normals_step_loss(net: nn.Module, batch: Mapping[str, torch.Tensor], object_weight: float = 1.0):
    """``normal_loss`` of the normal net on one batch of ``stage1_batch``."""
    return normal_loss(net(batch["rgb"]), batch["normals_true"], batch["normal_mask"], batch["true_mask"],
                       object_weight)


def train_stage1(
    out_dir: str | os.PathLike,
    dataset: PatchDataset,
    settings: Stage1Settings,
    norm: NormConstants,
    budget: Budget,
    data_fingerprint: Mapping[str, Any],
    *,
    max_steps: int | None = None,
    stop: StopFlag | None = None,
) -> LoopOutcome:
    """Train (or resume) one stage-1 net in ``out_dir``; writes ``net.pt`` and ``done.json`` at the end.

    Parameters
    ----------
    out_dir : path
        ``state.pt``, ``log.jsonl``, and when finished ``net.pt`` and ``done.json``.
    dataset : PatchDataset
        Its seed fixes the augmentations.
    settings : Stage1Settings
    norm : NormConstants
    budget : Budget
    data_fingerprint : mapping
        What the data depends on (recorded; a resume on other data is refused).
    max_steps, stop
        See ``export.train.loop.run_loop``.
    """
    out_dir = Path(out_dir)
    if (out_dir / DONE_FILE).exists():
        done = read_json(out_dir / DONE_FILE)
        return LoopOutcome(True, done["step"], done["step"], 0.0, 0)
    net = build_net(settings)
    if settings.epochs == 0:
        _save_net(out_dir, trained_net(net), settings, 0)
        return LoopOutcome(True, 0, 0, 0.0, 0)
    spec = LoopSpec(settings.epochs, settings.batch_size, settings.seed, settings.checkpoint_every, {
        "settings": asdict(settings), "data": dict(data_fingerprint), "norm": asdict(norm),
        "augment": asdict(dataset.augment), "geometry": asdict(dataset.geometry), "data_seed": dataset.seed,
    }, settings.precision)
    optimizer, scheduler = build_optimizer(net, settings, settings.epochs * spec.steps_per_epoch(len(dataset)))

    def make_batch(epoch: int, items: np.ndarray) -> dict[str, torch.Tensor]:
        return stage1_batch(dataset.patches(epoch, items), norm)

    if settings.net == "depth":
        def loss_fn(model, batch):
            return depth_step_loss(model, batch, settings.smooth_weight, settings.relief_weight)
    else:
        def loss_fn(model, batch):
            return normals_step_loss(model, batch, settings.object_weight)
    outcome = run_loop(out_dir, net, optimizer, scheduler, len(dataset), make_batch, loss_fn, spec, budget,
                       max_steps=max_steps, stop=stop)
    if outcome.finished:
        _save_net(out_dir, trained_net(net), settings, outcome.step)
    return outcome


def _save_net(out_dir: Path, net: nn.Module, settings: Stage1Settings, step: int) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({"format": NET_FORMAT, "net": settings.net, "config": net.config,
                       "state_dict": net.state_dict()}, out_dir / NET_FILE)
    atomic_write_json(out_dir / DONE_FILE, {"step": step, "settings": asdict(settings)})


def load_net(path: str | os.PathLike, net: str) -> nn.Module:
    """A trained stage-1 net from its ``net.pt``, in eval mode."""
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as exc:
        raise ModelError(path, f"cannot read the trained {net} net: {exc}") from exc
    if d.get("format") != NET_FORMAT or d.get("net") != net:
        raise ModelError(path, f"not a trained {net} net (format {d.get('format')!r}, net {d.get('net')!r})")
    model = DepthNet(**d["config"]) if net == "depth" else NormalNet(**d["config"])
    model.load_state_dict(d["state_dict"])
    return model.eval()


def freeze_stage1(depth_net: nn.Module, normal_net: nn.Module, path: str | os.PathLike,
                  provenance: Mapping[str, Any]) -> Stage1Net:
    """Both nets as one frozen ``Stage1Net``, saved atomically with ``save_checkpoint``."""
    net = Stage1Net(depth_net, normal_net).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_checkpoint(tmp, net, "stage1", provenance)
    os.replace(tmp, path)
    return net


@torch.no_grad()
def predict_stage1(net: Stage1Net, patches: Sequence[Patch], norm: NormConstants, chunk: int = 16
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Completed depth (B, P, P) metres and normals (B, P, P, 3) of patches, as the Estimator
    computes them from the stage-1 graph (eval mode, ``denormalize_depth``, channels last)."""
    net.eval()
    depths, normals = [], []
    for k in range(0, len(patches), chunk):
        batch = stage1_batch(patches[k:k + chunk], norm)
        d_out, n_out = net(batch["rgb"], batch["depth"])
        depths.append(normalize.denormalize_depth(d_out[:, 0].numpy(), batch["lo"].numpy(), batch["hi"].numpy()))
        normals.append(np.transpose(n_out.numpy(), (0, 2, 3, 1)))
    return np.concatenate(depths), np.concatenate(normals)
