"""Reader of the ClearPose dataset layout (docs/SPEC.md §3.2); real ClearPose and generated data alike.

```
<root>/objects.csv                    id,name per line
<root>/model/<name>/<name>.obj        meshes, metres
<root>/<set>/<scene>/metadata.mat     one struct per frame key, or <frame>-meta.mat per frame
<root>/<set>/<scene>/<frame>-{color,depth,depth_true,label,normal_true}.png
```

Poses are returned box-centred (docs/SPEC.md §1.5: ``t_box = t + R c`` with c the centre of the
mesh's tight box) with the mesh's box extents as the size. The .mat metadata is read and checked
in ``mat.py``.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..categories import BY_NAME, category_of_object
from ..errors import DatasetError, InputError
from ..geometry import rotation_problem
from . import images as imageio
from .frames import FrameRef
from .mat import parse_frame_meta, read_mat
from .meshes import mesh_box
from .walk import TreeWalk, file_problem, natural_key

OBJECTS_CSV = "objects.csv"
MODEL_DIR = "model"
SCENE_METADATA = "metadata.mat"
FRAME_META_SUFFIX = "-meta.mat"
# Real ClearPose poses are stored as floats with small rounding errors in R.
ROTATION_TOLERANCE = 1e-3
# Scenes whose parsed metadata.mat stays in memory. scipy decompresses every variable of a
# compressed file even to read one of them, so a frame costs as much as its whole scene:
# loading a scene once serves all its frames (a few MB per ClearPose scene).
_SCENE_CACHE_SIZE = 4


# ---------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Instance:
    """One annotated object of a frame, in the conventions of docs/SPEC.md §1.5.

    Attributes
    ----------
    object_id : int
        Its id in objects.csv and its value in the frame's label image.
    name, category : str
        Object name (``water_cup_3``) and category name (``water_cup``).
    R : (3, 3) float64
        Object to camera rotation (the metadata's rotation, projected onto the nearest rotation).
    t : (3,) float64
        Centre of the object's tight mesh box in the camera frame, metres (re-centred pose).
    size : (3,) float64
        Full extents of the mesh box, metres.
    """

    object_id: int
    name: str
    category: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray


@dataclass(frozen=True, eq=False)
class Frame:
    """One loaded frame.

    Attributes
    ----------
    key : str
        ``"<set>/<scene>/<frame id>"`` (the prediction file's ``frame``).
    rgb : (H, W, 3) uint8
        Colour, RGB order.
    depth : (H, W) float32
        Raw sensor depth, metres, 0 = invalid.
    depth_true, normals : ndarray or None
        Ground-truth depth (H, W) float32 metres and normals (H, W, 3) float32 (unit, or 0
        where none); None when the dataset was opened with ``load_true=False``.
    label : (H, W) int32
        Object id per pixel, 0 = background; distractor values (above the highest id of
        objects.csv) are set to 0.
    K : (3, 3) float64
        Intrinsics.
    depth_unit : float
        Metres per raw depth unit (``1 / factor_depth``).
    instances : tuple of Instance
        Annotated objects whose names map to a category, in ``cls_indexes`` order.
    skipped : tuple of (int, str, str)
        ``(object_id, name, reason)`` of annotated objects that are not estimated.
    """

    key: str
    rgb: np.ndarray
    depth: np.ndarray
    depth_true: np.ndarray | None
    normals: np.ndarray | None
    label: np.ndarray
    K: np.ndarray
    depth_unit: float
    instances: tuple[Instance, ...]
    skipped: tuple[tuple[int, str, str], ...]


# ---------------------------------------------------------------- small pure helpers


def box_centred_translation(R: np.ndarray, t: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Translation of a pose re-expressed about the mesh's box centre (docs/SPEC.md §1.5).

    Parameters
    ----------
    R : (3, 3) float
        Model to camera rotation.
    t : (3,) float
        Model origin in the camera frame.
    centre : (3,) float
        Box centre c in model coordinates.

    Returns
    -------
    (3,) float64
        ``t + R c``: where the box centre lies in the camera frame.
    """
    R, t, centre = (np.asarray(a, dtype=np.float64) for a in (R, t, centre))
    return t + R @ centre


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to a near-rotation in the Frobenius norm (its polar factor).

    Parameters
    ----------
    R : (3, 3) float
        A matrix with positive determinant.

    Returns
    -------
    (3, 3) float64
        ``U V^T`` of the SVD ``R = U S V^T``, with the sign fixed so that det = +1.
    """
    u, _, vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


# ---------------------------------------------------------------- objects and meshes


def read_objects_csv(path: str | Path) -> dict[int, str]:
    """Read an ``id,name`` object table (ClearPose ``objects.csv``).

    Blank lines and whitespace around fields are ignored; a first row whose id is not an
    integer is taken as a header.

    Returns
    -------
    dict[int, str]
        Object id (>= 1; 0 is background) to object name.

    Raises
    ------
    DatasetError
        Missing file, a malformed row or a duplicate id (``field`` names the line number).
    """
    path = Path(path)
    problem = file_problem(path)
    if problem:
        raise DatasetError(path, problem)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read: {exc}") from exc
    objects: dict[int, str] = {}
    first_row = True
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = [field.strip() for field in line.split(",")]
        is_first, first_row = first_row, False
        if is_first and len(fields) == 2 and not re.fullmatch(r"[+-]?\d+", fields[0]):
            continue
        if len(fields) != 2 or not fields[1] or not re.fullmatch(r"\d+", fields[0]):
            problem = f"expected 'id,name' with an integer id, got {line.strip()!r}"
            raise DatasetError(path, problem, f"line {number}")
        object_id = int(fields[0])
        if object_id < 1:
            raise DatasetError(path, f"id {object_id} must be >= 1 (0 is background)", f"line {number}")
        if object_id in objects:
            raise DatasetError(path, f"duplicate id {object_id}", f"line {number}")
        objects[object_id] = fields[1]
    if not objects:
        raise DatasetError(path, "no 'id,name' row")
    return objects


def find_dataset_root(path: str | Path) -> Path:
    """The nearest folder at or above ``path`` that holds objects.csv (resolved, absolute)."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, "not a folder (expected the dataset root, a set or a scene folder)")
    start = path.resolve()
    for folder in (start, *start.parents):
        if (folder / OBJECTS_CSV).is_file():
            return folder
    raise DatasetError(path, f"no {OBJECTS_CSV} in this folder or in any folder above it")


def mesh_path(root: str | Path, name: str) -> Path:
    """``<root>/model/<name>/<name>.obj``."""
    return Path(root) / MODEL_DIR / name / f"{name}.obj"


def category_mean_sizes(root: str | Path, object_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """Mean full box extents per category over the dataset's meshes (the manifest's size prior).

    Parameters
    ----------
    root : str or Path
        The dataset root, or any folder inside it.
    object_ids : iterable of int, optional
        Objects to use (the training instances, for example); default: all of objects.csv.
        Objects whose names map to no category are left out.

    Returns
    -------
    dict[str, (3,) float64]
        Category name to mean extents (m), in category id order; categories without a mesh
        are absent.
    """
    root = find_dataset_root(root)
    objects = read_objects_csv(root / OBJECTS_CSV)
    if object_ids is None:
        ids = sorted(objects)
    else:
        ids = sorted({int(object_id) for object_id in object_ids})
        unknown = [object_id for object_id in ids if object_id not in objects]
        if unknown:
            raise InputError("object_ids", f"ids {unknown} are not in {root / OBJECTS_CSV}")
    extents: dict[str, list[np.ndarray]] = {}
    for object_id in ids:
        category = category_of_object(objects[object_id])
        if category is not None:
            extents.setdefault(category.name, []).append(mesh_box(mesh_path(root, objects[object_id]))[1])
    return {
        name: np.mean(extents[name], axis=0)
        for name in sorted(extents, key=lambda name: BY_NAME[name].id)
    }


# ---------------------------------------------------------------- the dataset


def _is_scene(folder: Path) -> bool:
    return (folder / SCENE_METADATA).is_file() or any(folder.glob(f"*{FRAME_META_SUFFIX}"))


class ClearPoseDataset:
    """Frames of a ClearPose-layout dataset, or of one set or one scene of it.

    Parameters
    ----------
    path : str or Path
        The dataset root (the folder with objects.csv), a set folder or a scene folder; the
        root is the nearest folder at or above ``path`` that holds objects.csv.
    load_true : bool
        Also read ``depth_true`` and ``normal_true`` images (required to exist when True).

    Attributes
    ----------
    root : Path
        The dataset root.
    objects : dict[int, str]
        objects.csv: object id to name.
    """

    def __init__(self, path: str | Path, *, load_true: bool = True):
        self.root = find_dataset_root(path)
        self.objects = read_objects_csv(self.root / OBJECTS_CSV)
        self.load_true = load_true
        self._max_id = max(self.objects)
        # Symbolic links: each real scene once; the loops and duplicates left out are in tree_notes.
        self._walk = TreeWalk(Path(path).resolve())
        self._scenes = self._find_scenes(Path(path).resolve())
        self.tree_notes: tuple[str, ...] = tuple(self._walk.notes)
        self._refs: list[FrameRef] | None = None
        self._boxes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._scene_metadata: OrderedDict[Path, dict] = OrderedDict()

    def __repr__(self) -> str:
        return f"ClearPoseDataset(root={str(self.root)!r}, scenes={len(self._scenes)})"

    def _find_scenes(self, start: Path) -> list[Path]:
        level = len(start.relative_to(self.root).parts)
        walk = self._walk
        if level == 0:
            sets = [folder for folder in walk.subfolders(start) if folder.name != MODEL_DIR and walk.enter(folder)]
            scenes = [scene for folder in sets for scene in walk.subfolders(folder)]
        elif level == 1 and start.name != MODEL_DIR:
            scenes = walk.subfolders(start)
        elif level == 2:
            if not _is_scene(start):
                raise DatasetError(start, f"not a scene: no {SCENE_METADATA} and no *{FRAME_META_SUFFIX}")
            return [start]
        else:
            raise DatasetError(start, f"not the dataset root {self.root}, nor a set or scene folder of it")
        scenes = [scene for scene in scenes if _is_scene(scene) and walk.enter(scene)]
        if not scenes:
            raise DatasetError(start, f"no scene folder (one with {SCENE_METADATA} or *{FRAME_META_SUFFIX})")
        return scenes

    @staticmethod
    def _frame_ids(scene: Path) -> list[str]:
        metadata = scene / SCENE_METADATA
        if metadata.is_file():
            ids = read_mat(metadata, names_only=True)
        else:
            ids = [path.name[: -len(FRAME_META_SUFFIX)] for path in scene.glob(f"*{FRAME_META_SUFFIX}")]
        return sorted(ids, key=natural_key)

    def refs(self) -> list[FrameRef]:
        """Every frame, sets, scenes and frames each in natural order (``set2`` before ``set10``).

        Frame ids are the variables of a scene's metadata.mat, or, in a scene without one, the
        prefixes of its ``<frame>-meta.mat`` files.
        """
        if self._refs is None:
            self._refs = [
                FrameRef(f"{scene.parent.name}/{scene.name}/{frame_id}", scene, frame_id)
                for scene in self._scenes
                for frame_id in self._frame_ids(scene)
            ]
        return list(self._refs)

    def __len__(self) -> int:
        return len(self.refs())

    def __iter__(self) -> Iterator[Frame]:
        for ref in self.refs():
            yield self.load(ref)

    def _frame_record(self, ref: FrameRef) -> tuple[Path, object, str]:
        """(metadata file, the frame's struct, field-name prefix) of a frame."""
        metadata = ref.scene_dir / SCENE_METADATA
        if metadata.is_file():
            variables = self._scene_variables(metadata)
            if ref.frame_id not in variables:
                raise DatasetError(metadata, "no such frame", ref.frame_id)
            return metadata, variables[ref.frame_id], f"{ref.frame_id}."
        frame_meta = ref.scene_dir / f"{ref.frame_id}{FRAME_META_SUFFIX}"
        variables = read_mat(frame_meta)
        return frame_meta, {k: v for k, v in variables.items() if not k.startswith("__")}, ""

    def _scene_variables(self, metadata: Path) -> dict:
        """All variables of a scene's metadata.mat, from a small least-recently-used cache."""
        if metadata in self._scene_metadata:
            self._scene_metadata.move_to_end(metadata)
        else:
            self._scene_metadata[metadata] = read_mat(metadata)
            if len(self._scene_metadata) > _SCENE_CACHE_SIZE:
                self._scene_metadata.popitem(last=False)
        return self._scene_metadata[metadata]

    def _mesh_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._boxes:
            centre, extents = mesh_box(mesh_path(self.root, name))
            centre.setflags(write=False)
            extents.setflags(write=False)
            self._boxes[name] = (centre, extents)
        return self._boxes[name]

    def load(self, ref: FrameRef) -> Frame:
        """Read and validate one frame.

        Raises
        ------
        DatasetError
            A missing or malformed file or field (see docs/DATASETS.md); the error names the
            file and, for metadata, the field.
        """
        meta_path, record, prefix = self._frame_record(ref)
        meta = parse_frame_meta(record, meta_path, prefix)
        unit = 1.0 / meta.factor_depth

        def image_path(suffix: str) -> Path:
            return ref.scene_dir / f"{ref.frame_id}-{suffix}.png"

        rgb = imageio.read_color(image_path("color"))
        images = {"depth": imageio.read_depth(image_path("depth"), unit)}
        images["label"] = imageio.read_label(image_path("label"))
        if self.load_true:
            images["depth_true"] = imageio.read_depth(image_path("depth_true"), unit)
            images["normal_true"] = imageio.read_normals(image_path("normal_true"))
        for suffix, image in images.items():
            if image.shape[:2] != rgb.shape[:2]:
                raise DatasetError(
                    image_path(suffix),
                    f"size {image.shape[1]}x{image.shape[0]} differs from the colour image's "
                    f"{rgb.shape[1]}x{rgb.shape[0]} ({image_path('color').name})",
                )
        label = images["label"]
        label[label > self._max_id] = 0

        instances, skipped = [], []
        for index, (object_id, pose) in enumerate(zip(meta.object_ids.tolist(), meta.poses, strict=True)):
            if object_id not in self.objects:
                problem = f"object id {object_id} is not in {self.root / OBJECTS_CSV}"
                raise DatasetError(meta_path, problem, prefix + "cls_indexes")
            problem = rotation_problem(pose[:, :3], ROTATION_TOLERANCE)
            if problem:
                problem = f"pose {index} (object {object_id}): {problem}"
                raise DatasetError(meta_path, problem, prefix + "poses")
            name = self.objects[object_id]
            category = category_of_object(name)
            if category is None:
                skipped.append((object_id, name, f"name {name!r} maps to none of the categories"))
                continue
            centre, extents = self._mesh_box(name)
            R = nearest_rotation(pose[:, :3])
            t = box_centred_translation(R, pose[:, 3], centre)
            instances.append(Instance(object_id, name, category.name, R, t, extents.copy()))

        return Frame(
            key=ref.key,
            rgb=rgb,
            depth=images["depth"],
            depth_true=images.get("depth_true"),
            normals=images.get("normal_true"),
            label=label,
            K=meta.K,
            depth_unit=unit,
            instances=tuple(instances),
            skipped=tuple(skipped),
        )
