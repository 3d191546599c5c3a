"""The handle net's data, training and export (docs/TRAINING.md, "The handle net").

The tableware's handle and the container's long side are in the mask's outline, which needs no
renderer: the masks are drawn here from procedural meshes (a wider variety than the rendered
sets', ``WIDE_TABLEWARE`` and ``_wide_container``) seen by random cameras, put through the
runtime's own upright view, and labelled with the azimuth of the mesh's x in it (the
container's up to its sign). Each step resumes; one command runs them all::

    python -m export.silhouette run --run-dir RUN [--models models] [--threads 2]

``data`` writes ``RUN/data.npz`` (the training views and two validation sets: held-out meshes
of the wide variety and of the rendered sets' own); ``train`` trains ``RUN/train/``; ``evaluate``
prints the validation table; ``add`` exports the graph into a model folder and names it in its
manifest (``handle`` entry), which makes the runtime take those categories' x from it.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import shlex
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from multiprocessing import Pool
from pathlib import Path

import cv2
import numpy as np

from export.synth import shapes
from export.synth.scene import look_at, rotation_axis_angle, rotation_z
from transnet_infer.categories import BY_NAME
from transnet_infer.errors import InputError, TransNetError
from transnet_infer.geometry import project
from transnet_infer.pipeline import silhouette

# The rendered sets' tableware, widened in every direction: the shipped net must carry over to
# shapes that no generator of ours drew.
WIDE_TABLEWARE = shapes.TablewareRanges(
    jug_p=0.35, radius=(0.024, 0.058), mug_height=(0.05, 0.14), jug_height=(0.09, 0.22), mug_top=(0.8, 1.35),
    jug_top=(0.65, 1.0), mug_belly=(0.9, 1.2), jug_belly=(1.0, 1.35), spout=(0.15, 0.55), handle_low=(0.06, 0.45),
    handle_high=(0.55, 0.94), tube=(0.0025, 0.008), tube_width=(0.004, 0.012), reach=(0.01, 0.042),
)
SETS = ("train", "val_wide", "val_rendered")
# The categories the net serves (the one-hot order of the view vector); their symmetries are
# transnet_infer.categories'.
CATEGORIES = ("tableware", "container")
SYMMETRY = {name: BY_NAME[name].symmetry for name in CATEGORIES}
# The stream of each set's meshes: no two sets share a mesh.
_SET_STREAM = {"train": 1, "val_wide": 2, "val_rendered": 3}
DATA_FILE = "data.npz"


@dataclass(frozen=True)
class ViewSettings:
    """How the training views are drawn: the upright view's constants (they go to the manifest)
    and the ranges of the cameras and of the estimate errors the runtime will see."""

    size: int = 64
    fill: float = 0.85
    supersample: int = 4
    length_scale: float = 0.1
    bins: int = 72
    distance: tuple[float, float] = (0.3, 1.6)
    elevation: tuple[float, float] = (10.0, 80.0)  # degrees above the table
    focal: tuple[float, float] = (420.0, 720.0)
    frames: tuple[tuple[int, int], ...] = ((640, 480), (848, 480), (1280, 720))
    roll_sd: float = 6.0  # degrees
    off_centre: float = 0.3  # the look-at point's offset from the object, times the distance
    t_along_sd: float = 0.015  # metres, along the ray to the centre
    t_across_sd: float = 0.003
    z_sd: float = 1.5  # degrees: z from the support plane
    z_loose_p: float = 0.2  # the share of views whose z is the network's (not upright on a found plane)
    z_loose_sd: float = 6.0
    occlude_p: float = 0.25
    morph_p: float = 0.2
    min_pixels: int = 40


def rasterize(mesh: shapes.Mesh, R: np.ndarray, centre: np.ndarray, K: np.ndarray, width: int,
              height: int) -> tuple[np.ndarray, tuple[int, int]] | None:
    """The mesh's mask in a camera (``R``'s columns: its axes in the mesh's frame; at ``centre``),
    as the window of the frame that holds it.

    Returns
    -------
    (numpy.ndarray, (int, int)) or None
        The (h, w) bool window and its frame pixel (u0, v0); None where a vertex lies within 1 cm
        of the camera plane or behind it, or the mesh is outside the frame.
    """
    p = (mesh.vertices - centre) @ R
    if not (p[:, 2] > 0.01).all():
        return None
    uv = np.stack(project(K, p), axis=1)
    lo = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
    hi = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, [width, height])
    if (hi <= lo).any():
        return None
    window = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    # A closed mesh's outline is the union of its faces toward the camera; one by one, because
    # fillPoly given several contours fills their overlaps by parity.
    a, b, c = (p[mesh.faces[:, k]] for k in range(3))
    facing = np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0
    tri = np.round((uv[mesh.faces[facing]] - lo) * 16).astype(np.int32)
    for t in tri:
        cv2.fillConvexPoly(window, t, 1, lineType=cv2.LINE_8, shift=4)
    return window.astype(bool), (int(lo[0]), int(lo[1]))


def _occlude(rng: np.random.Generator, window: np.ndarray) -> np.ndarray:
    """The window with an ellipse (an occluder in front) cut out of it, if that leaves 40 % or more."""
    vv, uu = np.nonzero(window)
    h, w = window.shape
    cut = np.zeros_like(window, dtype=np.uint8)
    centre = (int(rng.integers(uu.min(), uu.max() + 1)), int(rng.integers(vv.min(), vv.max() + 1)))
    axes = (max(1, int(rng.uniform(0.15, 0.5) * w)), max(1, int(rng.uniform(0.15, 0.5) * h)))
    cv2.ellipse(cut, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    left = window & ~cut.astype(bool)
    return left if left.sum() >= 0.4 * window.sum() else window


def sample_view(rng: np.random.Generator, mesh: shapes.Mesh, s: ViewSettings
                ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """One training view of ``mesh`` (standing upright at a random azimuth, seen by a random camera).

    Returns
    -------
    (numpy.ndarray, numpy.ndarray, float) or None
        The (S, S) float32 upright view, its two numbers (the sine of the elevation and the
        half-side over ``length_scale``), and the azimuth (radians) of the mesh's x in it; None
        when the draw gives no usable view (the caller draws again).
    """
    turn = rotation_z(rng.uniform(0, 2 * np.pi))
    obj = shapes.Mesh(mesh.vertices @ turn.T, mesh.faces)
    d = rng.uniform(*s.distance)
    elev, azim = np.radians(rng.uniform(*s.elevation)), rng.uniform(0, 2 * np.pi)
    centre = d * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    target = rng.uniform(-1, 1, 3) * s.off_centre * d * np.array([1.0, 1.0, 0.5])
    view = look_at(centre, target, np.radians(rng.normal(0, s.roll_sd)))
    width, height = s.frames[int(rng.integers(len(s.frames)))]
    f = rng.uniform(*s.focal) * width / 640
    K = np.array([[f, 0, width / 2 + rng.normal(0, 5)], [0, f, height / 2 + rng.normal(0, 5)], [0, 0, 1]])
    R_obj, t = view.world_to_camera(turn, np.zeros(3))
    u, v = project(K, t)
    if not (0 <= u < width and 0 <= v < height):
        return None
    drawn = rasterize(obj, view.R_wc, view.C, K, width, height)
    if drawn is None or drawn[0].sum() < s.min_pixels:
        return None
    window, origin = drawn
    if rng.random() < s.occlude_p:
        window = _occlude(rng, window)
    if rng.random() < s.morph_p:
        kernel = np.ones((3, 3), np.uint8)
        op = cv2.erode if rng.random() < 0.5 else cv2.dilate
        changed = op(window.astype(np.uint8), kernel).astype(bool)
        window = changed if changed.sum() >= s.min_pixels else window
    ray = t / np.linalg.norm(t)
    across = rng.normal(0, s.t_across_sd, 3)
    t_est = t + ray * rng.normal(0, s.t_along_sd) + across - (across @ ray) * ray
    tilt_axis = np.cross(R_obj[:, 2], rng.normal(size=3))
    z_sd = s.z_loose_sd if rng.random() < s.z_loose_p else s.z_sd
    z_est = rotation_axis_angle(tilt_axis, np.radians(rng.normal(0, z_sd))) @ R_obj[:, 2]
    frame = silhouette.view_frame(t_est, z_est)
    if frame is None:
        return None
    upright = silhouette.upright_view(window, K, origin, frame, s.size, s.fill, s.supersample)
    if upright is None:
        return None
    patch, half = upright
    x = R_obj[:, 0]
    numbers = np.array(silhouette.view_numbers(frame, half, t_est, s.length_scale), np.float32)
    return patch.astype(np.float32), numbers, silhouette.azimuth(x - (x @ z_est) * z_est, frame)


def _wide_container(rng: np.random.Generator) -> shapes.Mesh:
    """A container of the rendered sets' family stretched along each axis, turned a quarter about z
    where the stretch made y the longer side (x is the long side by definition)."""
    mesh = shapes.container(rng)
    v = mesh.vertices * rng.uniform([0.8, 0.8, 0.8], [1.25, 1.25, 1.3])
    if np.ptp(v[:, 1]) > np.ptp(v[:, 0]):
        v = v @ rotation_z(np.pi / 2).T
    return shapes.box_centred(shapes.Mesh(v, mesh.faces))


def _mesh(seed: int, name: str, category: str, index: int) -> shapes.Mesh:
    rng = np.random.default_rng([seed, _SET_STREAM[name], CATEGORIES.index(category), index, 0])
    if category == "container":
        return shapes.container(rng) if name == "val_rendered" else _wide_container(rng)
    ranges = shapes.DEFAULT_TABLEWARE if name == "val_rendered" else WIDE_TABLEWARE
    mesh = shapes.tableware(rng, ranges)
    if name == "val_rendered":
        return mesh
    # A mild stretch of the whole mesh: sections that are not round, proportions no generator drew.
    return shapes.Mesh(mesh.vertices * rng.uniform([0.9, 0.9, 0.88], [1.1, 1.1, 1.12]), mesh.faces)


def _views_of_mesh(args: tuple[int, str, str, int, int, ViewSettings]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    seed, name, category, index, n, s = args
    mesh = _mesh(seed, name, category, index)
    rng = np.random.default_rng([seed, _SET_STREAM[name], CATEGORIES.index(category), index, 1])
    masks, numbers, phis = [], [], []
    while len(masks) < n:
        got = sample_view(rng, mesh, s)
        if got is not None:
            masks.append(np.round(got[0] * 255).astype(np.uint8))
            numbers.append(got[1])
            phis.append(got[2])
    return np.stack(masks), np.stack(numbers), np.array(phis, np.float32)


def make_set(seed: int, name: str, meshes: int, views: int, s: ViewSettings, workers: int = 1,
             categories: Sequence[str] = CATEGORIES) -> dict[str, np.ndarray]:
    """``meshes`` x ``views`` views of set ``name`` for each of ``categories`` (a pure function of
    its arguments but ``workers``).

    Returns {"mask": (n, S, S) uint8 coverage x 255, "view": (n, 2) float32, "azimuth": (n,) float32,
    "category": (n,) int8 the index into ``categories``, "mesh": (n,) int32 the mesh index}.
    """
    if name not in SETS:
        raise InputError("name", f"must be one of {SETS}, got {name!r}")
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown or not categories:
        raise InputError("categories", f"must be some of {CATEGORIES}, got {list(categories)}")
    jobs = [(seed, name, c, i, views, s) for c in categories for i in range(meshes)]
    if workers > 1:
        with Pool(workers) as pool:
            parts = pool.map(_views_of_mesh, jobs, chunksize=8)
    else:
        parts = [_views_of_mesh(j) for j in jobs]
    n = meshes * views
    return {"mask": np.concatenate([p[0] for p in parts]), "view": np.concatenate([p[1] for p in parts]),
            "azimuth": np.concatenate([p[2] for p in parts]),
            "category": np.repeat(np.arange(len(categories), dtype=np.int8), n),
            "mesh": np.tile(np.repeat(np.arange(meshes, dtype=np.int32), views), len(categories))}


@dataclass(frozen=True)
class DataSettings:
    """How many meshes and views of each category each set holds, the categories (the order of
    the view vector's one-hot), and the seed that draws them all."""

    seed: int = 0
    train_meshes: int = 3000
    train_views: int = 20
    val_meshes: int = 300
    val_views: int = 10
    categories: tuple[str, ...] = CATEGORIES


def write_data(run_dir: Path, data: DataSettings, view: ViewSettings, workers: int) -> Path:
    """``RUN/data.npz`` with every set (kept when its settings match; refused when they differ)."""
    path = run_dir / DATA_FILE
    settings = {"data": asdict(data), "view": asdict(view)}
    if path.exists():
        with np.load(path) as saved:
            if json.loads(str(saved["settings"])) != json.loads(json.dumps(settings)):
                raise InputError("run-dir", f"{path} was made with other settings; use another run folder")
        return path
    arrays = {}
    for name in SETS:
        meshes, views = (data.train_meshes, data.train_views) if name == "train" else (data.val_meshes, data.val_views)
        got = make_set(data.seed, name, meshes, views, view, workers, data.categories)
        arrays.update({f"{name}/{k}": v for k, v in got.items()})
        print(f"[export.silhouette] {name}: {len(got['azimuth'])} views of {meshes} meshes of each of "
              f"{', '.join(data.categories)}", flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / f".{DATA_FILE}.tmp.npz"
    np.savez(tmp, settings=json.dumps(settings), **arrays)
    tmp.replace(path)
    return path


# ---------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainSettings:
    """The handle net's training: AdamW, linear warm-up then cosine decay per step, soft labels."""

    epochs: int = 10
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: float = 0.03
    width: int = 24
    label_sd: float = 5.0  # degrees: the spread of the target over the bins
    seed: int = 0
    # bf16 autocast made a step of this net 17x slower than fp32 on the project's AMD EPYC (AVX-512
    # BF16, no AMX; 4.0 against 0.23 s at batch 128, 2 threads): small convolutions gain nothing.
    precision: str = "fp32"
    checkpoint_every: int = 200


def soft_labels(phi, bins: int, sd_deg: float, two_fold=None):
    """(n, bins) targets: a wrapped Gaussian of ``sd_deg`` around each azimuth, summing to 1; where
    ``two_fold`` (a bool per row) is set, half of the mass at the azimuth and half opposite it."""
    import torch

    centres = torch.as_tensor(silhouette.bin_centres(bins), dtype=torch.float32)
    phi = torch.as_tensor(phi, dtype=torch.float32)[:, None]

    def bump(at):
        diff = torch.remainder(at - centres + math.pi, 2 * math.pi)
        w = torch.exp(-0.5 * ((diff - math.pi) / math.radians(sd_deg)) ** 2)
        return w / w.sum(dim=1, keepdim=True)

    target = bump(phi)
    if two_fold is not None:
        fold = torch.as_tensor(np.asarray(two_fold, dtype=bool))[:, None]
        target = torch.where(fold, 0.5 * (target + bump(phi + math.pi)), target)
    return target


def _batch(arrays: Mapping[str, np.ndarray], items: np.ndarray, flip: np.ndarray, categories: int):
    """Tensors of ``items``, those with ``flip`` mirrored left to right (their azimuth negated)."""
    import torch

    mask = arrays["mask"][items].astype(np.float32) / 255.0
    mask[flip] = mask[flip][:, :, ::-1]
    phi = np.where(flip, -arrays["azimuth"][items], arrays["azimuth"][items])
    view = silhouette.view_vector(arrays["view"][items], arrays["category"][items], categories)
    return (torch.from_numpy(np.ascontiguousarray(mask[:, None])), torch.from_numpy(view),
            torch.from_numpy(phi.astype(np.float32)))


def _sets(path: Path) -> dict[str, dict[str, np.ndarray]]:
    with np.load(path) as f:
        return {name: {k: f[f"{name}/{k}"] for k in ("mask", "view", "azimuth", "category", "mesh")}
                for name in SETS}


def _data_settings(path: Path) -> dict:
    """The ``DataSettings`` (as a dict) that ``RUN/data.npz`` was drawn with."""
    with np.load(path) as f:
        return json.loads(str(f["settings"]))["data"]


def _data_categories(path: Path) -> tuple[str, ...]:
    return tuple(_data_settings(path)["categories"])


CHECKPOINT_FILE = "handle.pt"
CHECKPOINT_FORMAT = "transnet_infer.checkpoint.handle"


def train(run_dir: Path, settings: TrainSettings, view: ViewSettings, budget=None, stop=None):
    """Train ``RUN/train/`` (resumable; within ``budget``, a ``loop.Budget``, until ``stop``, a
    ``loop.StopFlag``, asks) and write ``RUN/handle.pt`` once it is done."""
    import torch

    from export.nets.silhouette import SilhouetteNet
    from export.train.loop import Budget, LoopSpec, StopFlag, run_loop, warmup_cosine

    data = _sets(run_dir / DATA_FILE)["train"]
    categories = _data_categories(run_dir / DATA_FILE)
    two_fold = np.array([silhouette.PERIODS[SYMMETRY[c]] == 2 for c in categories])[data["category"]]
    n = len(data["azimuth"])
    torch.manual_seed(settings.seed)
    net = SilhouetteNet(view.size, view.bins, settings.width, silhouette.one_hot_length(len(categories)))
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    total = settings.epochs * (n // settings.batch_size)
    warm = max(1, round(settings.warmup * total))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: warmup_cosine(step, total, warm))

    def make_batch(epoch: int, items: np.ndarray):
        flip = np.random.default_rng([settings.seed, epoch, int(items[0]), 7]).random(len(items)) < 0.5
        return (*_batch(data, items, flip, len(categories)), two_fold[items])

    def loss_fn(model, batch):
        mask, numbers, phi, fold = batch
        logits = model(mask, numbers)
        target = soft_labels(phi, view.bins, settings.label_sd, fold)
        loss = -(target * torch.log_softmax(logits, dim=1)).sum(dim=1).mean()
        return loss, {"ce": loss}

    spec = LoopSpec(settings.epochs, settings.batch_size, settings.seed, settings.checkpoint_every,
                    {"train": asdict(settings), "view": asdict(view), "items": n, "categories": list(categories)},
                    settings.precision)
    if stop is None:
        with StopFlag() as own:
            outcome = run_loop(run_dir / "train", net, opt, sched, n, make_batch, loss_fn, spec,
                               budget or Budget(None), stop=own)
    else:
        outcome = run_loop(run_dir / "train", net, opt, sched, n, make_batch, loss_fn, spec, budget or Budget(None),
                           stop=stop)
    if outcome.finished:
        torch.save({"format": CHECKPOINT_FORMAT, "config": net.config, "state_dict": net.state_dict(),
                    "settings": {"train": asdict(settings), "view": asdict(view)}}, run_dir / CHECKPOINT_FILE)
    return outcome


def load_net(run_dir: Path):
    """The trained net of ``RUN/handle.pt``, in eval mode, and the settings it was trained with."""
    import torch

    from export.nets.silhouette import SilhouetteNet

    path = run_dir / CHECKPOINT_FILE
    if not path.exists():
        raise InputError("run-dir", f"{path} does not exist: run the train step to the end first")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError("run-dir", f"{path} is not a handle checkpoint")
    net = SilhouetteNet.from_config(ckpt["config"])
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt["settings"]


def angle_error(a, b, period: int = 1) -> np.ndarray:
    """|a - b| of azimuths (radians) in degrees, wrapped to [0, 180 / period] (``period`` 2: an
    axis known up to its sign)."""
    d = np.angle(np.exp(1j * period * (np.asarray(a) - np.asarray(b)))) / period
    return np.degrees(np.abs(d))


def predict_sets(net, arrays: Mapping[str, np.ndarray], window: int, categories: Sequence[str], batch: int = 512
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth, confidence) of every view of a set, as the runtime reads them (the two-fold
    categories' folded)."""
    import torch

    logits = []
    with torch.no_grad():
        for s in range(0, len(arrays["azimuth"]), batch):
            items = np.arange(s, min(s + batch, len(arrays["azimuth"])))
            mask, numbers, _ = _batch(arrays, items, np.zeros(len(items), bool), len(categories))
            logits.append(net(mask, numbers).numpy())
    periods = [silhouette.PERIODS[SYMMETRY[categories[c]]] for c in arrays["category"]]
    read = [silhouette.read_azimuth(row, window, period)
            for row, period in zip(np.concatenate(logits), periods, strict=True)]
    return np.array([r[0] for r in read]), np.array([r[1] for r in read])


def evaluate(run_dir: Path, window: int, thresholds: Sequence[float] = (0.0, 0.3, 0.5, 0.7)) -> dict:
    """Per validation set, category and confidence threshold: the share of views kept and, of
    those, the median azimuth error and the shares within 10 and 20 degrees."""
    net, _ = load_net(run_dir)
    categories = _data_categories(run_dir / DATA_FILE)
    out = {}
    sets = _sets(run_dir / DATA_FILE)
    for name in SETS[1:]:
        phi, conf = predict_sets(net, sets[name], window, categories)
        for c, category in enumerate(categories):
            mine = sets[name]["category"] == c
            period = silhouette.PERIODS[SYMMETRY[category]]
            err = angle_error(phi[mine], sets[name]["azimuth"][mine], period)
            rows = {}
            for th in thresholds:
                keep = conf[mine] >= th
                e = err[keep]
                rows[f"{th:g}"] = {"kept": float(keep.mean() * 100),
                                   "median": float(np.median(e)) if len(e) else None,
                                   "within10": float((e < 10).mean() * 100) if len(e) else None,
                                   "within20": float((e < 20).mean() * 100) if len(e) else None}
            out[f"{name}/{category}"] = rows
    return out


# ---------------------------------------------------------------- export


@functools.lru_cache(maxsize=8)
def handle_side_offset(ranges: shapes.TablewareRanges = shapes.DEFAULT_TABLEWARE, meshes: int = 2000,
                       seed: int = 0) -> float:
    """The mean distance (m), along x, from a tableware body's axis to the centre of its box.

    Stage 2 is trained on meshes of the rendered sets' family and cannot tell which side the
    handle is on, so its centre lies near the body's axis (docs/RESULTS.md); with x known, the
    runtime moves the centre this far along it (the manifest's ``centre_shift``).
    """
    total = 0.0
    for i in range(meshes):
        v = shapes.merge(shapes.tableware_parts(np.random.default_rng([seed, 4, i]), ranges)).vertices
        total += (v[:, 0].max() + v[:, 0].min()) / 2
    return total / meshes


HANDLE_FILE = "handle.onnx"
DEFAULT_WINDOW = 2  # bins each side of the best one that the runtime averages


def add_to_models(model_dir: Path, run_dir: Path, window: int = DEFAULT_WINDOW, min_confidence: float = 0.0,
                  command: str = "") -> Path:
    """Export ``RUN/handle.pt`` as ``handle.onnx`` into a model folder and name it in the manifest.

    The graph serves the categories it was trained on (``DataSettings.categories``, in the order
    of its view vector's one-hot); each must be a category of the folder with the symmetry the
    net was trained for. The graph's metadata repeats the folder's manifest facts (as stage 1's
    and stage 2's do); the manifest's ``handle`` entry carries what the runtime needs to feed and
    read it, and each category's ``centre_shift``: ``handle_side_offset()`` for the tableware,
    nothing for the container (its box is centred on its body). The manifest is replaced last,
    atomically; the other graphs are not touched.
    """
    import onnx
    import torch

    from export.nets.silhouette import SILHOUETTE_INPUTS, SILHOUETTE_OUTPUTS
    from export.to_onnx import _export_graph, _git_commit, _stamp, portable_provenance
    from transnet_infer.models import HANDLE_ENTRY, MANIFEST_NAME, load_manifest

    manifest = load_manifest(model_dir)
    known = {c.name: c for c in manifest.categories}
    data = _data_settings(run_dir / DATA_FILE)
    categories = tuple(data["categories"])
    for name in categories:
        if name not in known or known[name].symmetry != SYMMETRY[name]:
            raise InputError("categories", f"{name!r} is not a category of {model_dir} with symmetry "
                                           f"{SYMMETRY[name]!r}")
    if not 0.0 <= min_confidence <= 1.0:
        raise InputError("min_confidence", f"must be in [0, 1], got {min_confidence}")
    net, settings = load_net(run_dir)
    v = settings["view"]
    if not 0 <= window < v["bins"] // 4:
        raise InputError("window", f"must be in [0, {v['bins'] // 4}), got {window}")
    s = v["size"]
    tmp = model_dir / f".{HANDLE_FILE}.tmp"
    example = (torch.rand(2, 1, s, s), torch.rand(2, net.view_features))
    batch = torch.export.Dim("batch", min=1)
    _export_graph(net, example, (SILHOUETTE_INPUTS, SILHOUETTE_OUTPUTS),
                  {"mask": {0: batch}, "view": {0: batch}}, tmp)
    expected = {"inputs": {"mask": [-1, 1, s, s], "view": [-1, net.view_features]},
                "outputs": {"azimuth_logits": [-1, v["bins"]]}}
    entry = _stamp(tmp, HANDLE_ENTRY, json.dumps(manifest.facts(), sort_keys=True), expected)
    onnx.checker.check_model(str(tmp))
    shift = round(handle_side_offset(), 6)
    entry.update({
        "file": HANDLE_FILE, "categories": list(categories), "fill": v["fill"], "supersample": v["supersample"],
        "length_scale": v["length_scale"], "window": window, "min_confidence": min_confidence,
        "centre_shift": {c: shift if c == "tableware" else 0.0 for c in categories},
        "provenance": portable_provenance({"command": command, "data": data, "train": settings["train"], "view": v,
                                           "torch_version": torch.__version__.split("+")[0],
                                           "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
                                               timespec="seconds"),
                                           "git_commit": _git_commit()}, run_dir),
    })
    raw = dict(manifest.raw)
    raw[HANDLE_ENTRY] = entry
    tmp.replace(model_dir / HANDLE_FILE)
    out = model_dir / MANIFEST_NAME
    part = model_dir / f".{MANIFEST_NAME}.tmp"
    part.write_text(json.dumps(raw, indent=2) + "\n")
    part.replace(out)
    load_manifest(model_dir)
    return out


# ---------------------------------------------------------------- command line


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m export.silhouette", description=__doc__.split("\n")[0])
    parser.add_argument("step", choices=("data", "train", "evaluate", "add", "run"))
    parser.add_argument("--run-dir", required=True, type=Path)
    parser.add_argument("--models", type=Path, help="model folder that add (and run) writes the graph into")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and of the training")
    parser.add_argument("--train-meshes", type=int, default=DataSettings.train_meshes)
    parser.add_argument("--train-views", type=int, default=DataSettings.train_views)
    parser.add_argument("--val-meshes", type=int, default=DataSettings.val_meshes)
    parser.add_argument("--val-views", type=int, default=DataSettings.val_views)
    parser.add_argument("--categories", default=",".join(CATEGORIES),
                        help=f"comma-separated, some of {', '.join(CATEGORIES)} (default all)")
    parser.add_argument("--epochs", type=int, default=TrainSettings.epochs)
    parser.add_argument("--batch-size", type=int, default=TrainSettings.batch_size)
    parser.add_argument("--width", type=int, default=TrainSettings.width)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default=TrainSettings.precision)
    parser.add_argument("--max-minutes", type=float, help="stop the training (resumable) after this long")
    parser.add_argument("--window", type=int, default=DEFAULT_WINDOW,
                        help="bins each side of the best one that are averaged")
    parser.add_argument("--min-confidence", type=float, default=0.0,
                        help="below this the runtime keeps stage 2's x (the probability within the window)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    data = DataSettings(args.seed, args.train_meshes, args.train_views, args.val_meshes, args.val_views,
                        tuple(c for c in args.categories.split(",") if c))
    view = ViewSettings()
    train_settings = replace(TrainSettings(), epochs=args.epochs, batch_size=args.batch_size, width=args.width,
                             seed=args.seed, precision=args.precision)
    try:
        if args.step in ("data", "run"):
            write_data(args.run_dir, data, view, args.threads)
        if args.step in ("train", "run"):
            from export.train.loop import Budget

            outcome = train(args.run_dir, train_settings, view, Budget(args.max_minutes))
            print(f"[export.silhouette] step {outcome.step} of {outcome.total_steps}"
                  f"{'' if outcome.finished else ' (stopped; run again to resume)'}", flush=True)
            if not outcome.finished:
                return 3
        if args.step in ("evaluate", "run"):
            print(json.dumps(evaluate(args.run_dir, args.window), indent=1))
        if args.step in ("add", "run") and args.models is not None:
            command = shlex.join(["python", "-m", "export.silhouette", *argv])
            path = add_to_models(args.models, args.run_dir, window=args.window,
                                 min_confidence=args.min_confidence, command=command)
            print(f"wrote {path}")
        elif args.step == "add":
            raise InputError("--models", "add needs the model folder to write into")
    except TransNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
