"""The generator: object library, scenes, frames, the dataset layout; parallel and resumable.

Scene i of a split is a pure function of (seed, split, i), frame f of (seed, split, i, f), so
the output does not depend on the number of workers or on the order in which scenes run.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from export.synth import render, sensor, writer
from export.synth.profiles import LEGACY_VARIETY, BaseCamera, Variety
from export.synth.scene import SPLITS, LibraryObject, SceneSpec, build_library, sample_scene, scene_rng
from transnet_infer.errors import DatasetError, InputError

#: ClearPose's camera at 640 x 480 (fx, fy, cx, cy), pixel-centre convention of docs/SPEC.md §1.1.
CLEARPOSE_K = (601.3, 601.3, 334.7, 248.0)
CLEARPOSE_SIZE = (640, 480)
_FRAME_STREAM = 1
_CAMERA_STREAM = 2


def scaled_intrinsics(width: int, height: int, fx: float = CLEARPOSE_K[0], fy: float = CLEARPOSE_K[1],
                      cx: float = CLEARPOSE_K[2], cy: float = CLEARPOSE_K[3],
                      base: tuple[int, int] = CLEARPOSE_SIZE) -> np.ndarray:
    """K of a camera given at ``base`` resolution, resampled to (width, height).

    Pixel-centre coordinates scale about the image corner: u' = (u + 0.5) s - 0.5.
    """
    sx, sy = width / base[0], height / base[1]
    return np.array([[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5], [0, 0, 1.0]])


def camera_intrinsics(cam: BaseCamera, width: int, height: int, focal_scale: float = 1.0,
                      shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """K of a base camera on a (width, height) frame: scaled by width / cam.width in both axes
    (fx = fy stays true; a frame of another aspect crops or extends the field vertically, the
    principal point keeping its offset from the centre), focal length times ``focal_scale``,
    principal point moved by ``shift`` pixels."""
    s = width / cam.width
    f = cam.f * s * focal_scale
    cx = (cam.cx + 0.5) * s - 0.5 + shift[0]
    cy = (cam.cy + 0.5 - cam.height / 2) * s + height / 2 - 0.5 + shift[1]
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SynthConfig:
    """Everything that fixes the content of a dataset (scene counts excepted: they can grow).

    ``K`` fixes every frame's intrinsics; ``K = None`` draws them per frame from the variety's
    base cameras and jitter. ``background`` = (scale, spp) renders only object windows at ``spp``
    and the rest of the frame at 1 / scale resolution and the lower spp; None renders each frame
    whole. ``universe`` picks the family of random streams (0: the original one; see
    scene.scene_rng), ``profile`` names the profile the settings came from.
    """

    seed: int = 0
    width: int = 320
    height: int = 240
    K: tuple[float, ...] | None = tuple(scaled_intrinsics(320, 240).ravel())
    spp: int = 24
    frames: int = 4
    train_instances: int = 20  # per category
    test_instances: int = 5  # per category
    max_depth: int = 12
    background: tuple[int, int] | None = None
    universe: int = 0
    profile: str = "legacy"
    variety: Variety = LEGACY_VARIETY

    def validate(self) -> None:
        """Raise InputError naming the first unusable field."""
        for name in ("width", "height", "spp", "frames", "max_depth"):
            if getattr(self, name) < 1:
                raise InputError(name, f"must be >= 1, got {getattr(self, name)}")
        self.variety.validate()
        Ks = [np.asarray(self.K, float).reshape(3, 3)] if self.K is not None else [
            camera_intrinsics(c, self.width, self.height) for c in self.variety.cameras]
        for K in Ks:
            if not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError("K", f"not an intrinsic matrix: {K.tolist()}")
        if self.background is not None:
            scale, spp = self.background
            if scale < 1 or spp < 1 or self.width % scale or self.height % scale:
                raise InputError("background", f"need scale >= 1 dividing {self.width} x {self.height} and spp >= 1, "
                                 f"got {self.background}")

    def frame_camera(self, split: str, index: int, frame: int) -> tuple[str, np.ndarray]:
        """Name of the base camera and K of frame ``frame`` of scene ``index`` of ``split``."""
        if self.K is not None:
            return "fixed", np.asarray(self.K, float).reshape(3, 3)
        v = self.variety
        rng = scene_rng(self.seed, split, index, _CAMERA_STREAM, frame, universe=self.universe)
        cam = v.cameras[int(rng.integers(len(v.cameras)))]
        focal = 1.0 + rng.uniform(-v.focal_jitter, v.focal_jitter)
        shift = rng.uniform(-v.principal_jitter, v.principal_jitter, 2)
        return cam.name, camera_intrinsics(cam, self.width, self.height, focal, (float(shift[0]), float(shift[1])))


def scene_dir(root: Path, split: str, index: int) -> Path:
    """<root>/<set>/<scene>: the set is the split's name, scenes are scene_00000, ..."""
    return Path(root) / split / f"scene_{index:05d}"


def mesh_path(root: Path, name: str) -> Path:
    return Path(root) / "model" / name / f"{name}.obj"


def _config_json(cfg: SynthConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def prepare_root(root: Path, cfg: SynthConfig) -> tuple[LibraryObject, ...]:
    """Create or re-open a dataset root: config, library meshes, objects.csv, splits.json.

    A root made with another configuration is refused (its frames would not match this one).
    """
    cfg.validate()
    root = Path(root)
    cfg_path = root / "synth_config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old != _config_json(cfg):
            diff = sorted(k for k in old.keys() | _config_json(cfg).keys() if old.get(k) != _config_json(cfg).get(k))
            raise DatasetError(cfg_path, f"was written with other settings ({', '.join(diff)}); use a new --out")
    library = build_library(cfg.seed, cfg.train_instances, cfg.test_instances, cfg.universe)
    for obj in library:
        path = mesh_path(root, obj.name)
        if not path.exists():
            writer.write_obj(path, obj.mesh)
    writer.write_objects_csv(root, {o.object_id: o.name for o in library})
    writer.write_json(root / "splits.json", {
        split: {"sets": [split], "objects": [o.name for o in library if o.split == split]} for split in SPLITS})
    writer.write_json(cfg_path, _config_json(cfg))
    return library


def max_label(library: tuple[LibraryObject, ...]) -> int:
    """Largest label value a frame can hold: library ids, then up to two distractors."""
    return max(o.object_id for o in library) + 2


def frame_record(spec: SceneSpec, view_index: int, label: np.ndarray, K: np.ndarray) -> dict[str, np.ndarray]:
    """metadata.mat struct of a frame: the transparent objects with at least one visible pixel."""
    view = spec.views[view_index]
    ids, poses, centers, boxes = [], [], [], []
    for p in spec.objects:
        vs, us = np.nonzero(label == p.object_id)
        if len(us) == 0:
            continue
        R, t = view.world_to_camera(p.R, p.t)
        uvw = K @ t
        ids.append(p.object_id)
        poses.append(np.column_stack([R, t]))
        centers.append(uvw[:2] / uvw[2])
        boxes.append([us.min(), vs.min(), us.max(), vs.max()])
    return writer.frame_record(K, np.array(ids), np.array(poses).reshape(-1, 3, 4), np.array(centers),
                               np.array(boxes))


def render_frame(spec: SceneSpec, handles: render.SceneHandles, cfg: SynthConfig, out: Path, split: str,
                 index: int, frame: int, label_dtype: type) -> None:
    """Render, ray-cast and sensor-simulate one frame, and write its five files into ``out``."""
    rng = scene_rng(cfg.seed, split, index, _FRAME_STREAM, frame, universe=cfg.universe)
    K, view = cfg.frame_camera(split, index, frame)[1], spec.views[frame]
    seed, exposure = int(rng.integers(2**31)), float(rng.uniform(0.8, 1.15))
    # ground truth first: its exact label image tells the renderer where the objects are
    gt = render.trace_ground_truth(handles, K, cfg.width, cfg.height, view)
    rgb = render.render_colour(handles, K, cfg.width, cfg.height, view, cfg.spp, seed=seed, exposure=exposure,
                               label=gt.label, background=cfg.background)
    raw = sensor.simulate(gt.depth, gt.depth_behind, gt.label, handles.glass_ids, sensor.sample_params(rng), rng)
    writer.write_frame(out, frame, rgb, raw.depth, gt.depth, gt.label, gt.normals, label_dtype)


def render_scene(root: Path, cfg: SynthConfig, library: tuple[LibraryObject, ...], split: str, index: int
                 ) -> int:
    """Render the missing frames of one scene, then write its metadata.mat and camera.json;
    returns frames rendered."""
    out = scene_dir(root, split, index)
    todo = [f for f in range(cfg.frames) if not writer.frame_done(out, f)]
    if not todo and (out / "metadata.mat").exists() and (out / "camera.json").exists():
        return 0
    spec = sample_scene(scene_rng(cfg.seed, split, index, universe=cfg.universe), library, split, cfg.frames,
                        cfg.variety)
    label_dtype = np.uint8 if max_label(library) <= 255 else np.uint16
    if todo:
        handles = render.load_scene(spec, {o.object_id: mesh_path(root, o.name) for o in library},
                                    cfg.max_depth)
        for f in todo:
            render_frame(spec, handles, cfg, out, split, index, f, label_dtype)
    records, cameras = {}, {}
    for f in range(cfg.frames):
        label = cv2.imread(str(writer.frame_paths(out, f)["label"]), cv2.IMREAD_UNCHANGED)
        if label is None:
            raise DatasetError(writer.frame_paths(out, f)["label"], "unreadable label image")
        name, K = cfg.frame_camera(split, index, f)
        records[f] = frame_record(spec, f, label, K)
        cameras[f"{f:06d}"] = {"camera": name, "width": cfg.width, "height": cfg.height, "K": K.tolist()}
    writer.write_metadata(out, records)
    # which base camera each frame drew (metadata.mat holds the same K; this names its origin)
    writer.write_json(out / "camera.json", cameras)
    return len(todo)


_WORKER: dict = {}


def _init_worker(root: str, cfg: SynthConfig, library: tuple[LibraryObject, ...], threads: int) -> None:
    render.set_threads(threads)
    _WORKER.update(root=Path(root), cfg=cfg, library=library)


def _run_job(job: tuple[str, int]) -> int:
    return render_scene(_WORKER["root"], _WORKER["cfg"], _WORKER["library"], *job)


def generate_dataset(root: Path, cfg: SynthConfig, scenes: dict[str, int], workers: int = 2,
             progress: bool = True) -> dict[str, float]:
    """Generate (or complete) a dataset: ``scenes`` maps split -> number of scenes.

    Parameters
    ----------
    root : Path
        Dataset root (created).
    cfg : SynthConfig
    scenes : dict
        e.g. {"train": 200, "test": 40}.
    workers : int
        Processes, one scene at a time each; Mitsuba threads per worker = cores // workers.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    dict
        frames rendered, seconds, frames per minute.
    """
    for split in scenes:
        if split not in SPLITS:
            raise InputError("split", f"must be one of {SPLITS}, got {split!r}")
    if workers < 1:
        raise InputError("workers", f"must be >= 1, got {workers}")
    library = prepare_root(root, cfg)
    jobs = [(split, i) for split, n in scenes.items() for i in range(n)]
    threads = max(1, (os.cpu_count() or 1) // workers)
    t0 = time.perf_counter()
    done = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="scene", desc="synth")
    results: Iterator[int]
    if workers == 1:
        _init_worker(str(root), cfg, library, threads)
        results = map(_run_job, jobs)
    else:
        pool = multiprocessing.get_context("spawn").Pool(workers, _init_worker, (str(root), cfg, library, threads))
        results = pool.imap_unordered(_run_job, jobs)
    try:
        for n in results:
            done += n
            if bar is not None:
                minutes = (time.perf_counter() - t0) / 60
                bar.set_postfix(frames=done, fpm=f"{done / max(minutes, 1e-9):.2f}")
                bar.update(1)
    finally:
        if workers > 1:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    return {"frames": done, "seconds": seconds, "frames_per_minute": done / max(seconds / 60, 1e-9)}
