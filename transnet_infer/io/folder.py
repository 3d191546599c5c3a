"""Reader of the generic folder layout: what a user's own camera writes, without ClearPose metadata.

```
<input>/[<sub/folders>/]<id>-color.png   RGB, 8-bit
                        <id>-depth.png   raw depth, uint16 (times depth_unit = metres)
                        <id>-label.png   instance id per pixel, 0 = background
                        camera.json      per folder: K, depth_unit, instances (optional)
                        <id>-meta.json   per frame: the same fields; they override camera.json's
```

The JSON fields: ``"K"`` (3 x 3 intrinsics), ``"depth_unit"`` (metres per raw depth unit,
never guessed), ``"instances"`` (label value -> category, as ``{"3": "water_cup"}``). A
category is a category name, an object name with a trailing ``_<digits>`` (``water_cup_3``),
or a category id (1..6). Names that map to no category (``beaker``) are skipped with a reason,
as in the ClearPose layout. Every frame folder is found by walking ``<input>``; frame keys are
the folder path relative to the input's parent plus the frame id (``capture/000000``). See
docs/CLI.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..categories import BY_ID, category_of_object
from ..errors import DatasetError, InputError
from ..inputs import check_intrinsics, is_integer, is_number
from . import images as imageio
from .frames import FrameRef
from .walk import TreeWalk, natural_key

COLOR_SUFFIX = "-color.png"
DEPTH_SUFFIX = "-depth.png"
LABEL_SUFFIX = "-label.png"
FRAME_META_SUFFIX = "-meta.json"
FOLDER_META = "camera.json"
META_FIELDS = ("K", "depth_unit", "instances")


# The generic folder's frames are referred to like ClearPose's: one type, under its older name too.
FolderFrameRef = FrameRef


@dataclass(frozen=True, eq=False)
class FolderFrame:
    """One loaded frame of a generic folder.

    Attributes
    ----------
    key : str
        ``"<folder relative to the input's parent>/<frame id>"``.
    rgb : (H, W, 3) uint8
        Colour, RGB order.
    depth : (H, W) float32
        Raw sensor depth in metres, 0 = invalid.
    label : (H, W) int32
        Instance id per pixel, 0 = background.
    K : (3, 3) float64
        Intrinsics.
    depth_unit : float
        Metres per raw depth unit.
    categories : dict[int, str]
        Instance id to category name, for the instances to estimate, in the JSON file's order.
    skipped : tuple of (int, str, str)
        ``(instance id, given name, reason)`` of instances that are not estimated.
    """

    key: str
    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    K: np.ndarray
    depth_unit: float
    categories: dict[int, str]
    skipped: tuple[tuple[int, str, str], ...]


def is_frame_folder(folder: Path) -> bool:
    """True when ``folder`` holds at least one ``<id>-color.png``."""
    return any(folder.glob(f"*{COLOR_SUFFIX}"))


def _frame_folders(root: Path, walk: TreeWalk) -> list[Path]:
    """Frame folders at or below ``root``, depth first in natural order; hidden folders skipped,
    each real directory once (``walk`` notes the symbolic links left out)."""
    found = [root] if is_frame_folder(root) else []
    for child in walk.subfolders(root):
        if walk.enter(child):
            found.extend(_frame_folders(child, walk))
    return found


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc.strerror or exc}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(path, f"not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(path, f"expected a JSON object, got {type(data).__name__}")
    return data


def parse_intrinsics(value: Any, path: Path) -> np.ndarray:
    """A 3 x 3 intrinsics matrix from JSON; DatasetError naming ``path`` and ``K`` otherwise."""
    # The Estimator's own rule (docs/SPEC.md §1.2), here so that the error names the file.
    try:
        return check_intrinsics(value)
    except InputError as exc:
        raise DatasetError(path, exc.problem, "K") from None


def parse_depth_unit(value: Any, path: Path) -> float:
    """Metres per raw depth unit from JSON: a finite number > 0."""
    if not is_number(value) or not math.isfinite(value) or value <= 0:
        raise DatasetError(path, f"must be a positive number of metres per raw unit, got {value!r}", "depth_unit")
    return float(value)


def parse_instances(value: Any, path: Path) -> tuple[dict[int, str], list[tuple[int, str, str]]]:
    """Split the JSON ``instances`` map into (id -> category name) and skipped entries.

    Parameters
    ----------
    value : object
        The parsed JSON value: an object whose keys are instance ids (positive integers written
        as strings) and whose values are category names, object names (``water_cup_3``) or
        category ids.
    path : Path
        The file, for messages.

    Returns
    -------
    (dict[int, str], list of (int, str, str))
        Category name per estimable instance, and ``(id, name, reason)`` per name that maps to
        no category.
    """
    if not isinstance(value, dict):
        problem = f'expected an object {{"<id>": "<category>"}}, got {type(value).__name__}'
        raise DatasetError(path, problem, "instances")
    categories: dict[int, str] = {}
    skipped: list[tuple[int, str, str]] = []
    for key, given in value.items():
        field = f"instances.{key}"
        if not (isinstance(key, str) and key.isdigit() and int(key) > 0):
            raise DatasetError(path, "instance ids must be positive integers (label values)", field)
        instance_id = int(key)
        if is_integer(given):
            if given not in BY_ID:
                raise DatasetError(path, f"category id {given} is not one of {sorted(BY_ID)}", field)
            categories[instance_id] = BY_ID[given].name
        elif isinstance(given, str):
            info = category_of_object(given)
            if info is None:
                skipped.append((instance_id, given, f"name {given!r} maps to none of the categories"))
            else:
                categories[instance_id] = info.name
        else:
            raise DatasetError(path, f"expected a category name or id, got {given!r}", field)
    return categories, skipped


class FolderDataset:
    """Frames of a generic folder (layout in the module docstring and docs/CLI.md).

    Parameters
    ----------
    path : str or Path
        A frame folder, or a folder with frame folders anywhere below it.

    Raises
    ------
    DatasetError
        ``path`` is not a folder, or no ``<id>-color.png`` lies at or below it.
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, "not a folder")
        self.root = path.resolve()
        walk = TreeWalk(self.root)
        folders = _frame_folders(self.root, walk)
        # Symbolic links left out (loops, second ways into a folder already read), one line each.
        self.tree_notes: tuple[str, ...] = tuple(walk.notes)
        if not folders:
            raise DatasetError(path, f"no *{COLOR_SUFFIX} in this folder or below it")
        base = self.root.parent
        self._refs = [
            FrameRef(f"{folder.relative_to(base).as_posix()}/{frame_id}", folder, frame_id)
            for folder in folders
            for frame_id in sorted(
                (p.name[: -len(COLOR_SUFFIX)] for p in folder.glob(f"*{COLOR_SUFFIX}")), key=natural_key
            )
        ]

    def __repr__(self) -> str:
        return f"FolderDataset(root={str(self.root)!r}, frames={len(self._refs)})"

    def refs(self) -> list[FrameRef]:
        """Every frame: folders depth first in natural order, frames in natural order of their ids."""
        return list(self._refs)

    def __len__(self) -> int:
        return len(self._refs)

    @staticmethod
    def metadata(ref: FrameRef) -> tuple[dict[str, Any], dict[str, Path]]:
        """The frame's merged JSON fields and, per field, the file it came from.

        ``<id>-meta.json`` overrides ``camera.json`` field by field; a field in neither is an error.
        """
        fields: dict[str, Any] = {}
        sources: dict[str, Path] = {}
        places = (ref.scene_dir / FOLDER_META, ref.scene_dir / f"{ref.frame_id}{FRAME_META_SUFFIX}")
        for path in places:
            if path.is_dir():
                raise DatasetError(path, "is a directory, not a JSON file")
            if path.is_file():
                data = _read_json(path)
                for name in META_FIELDS:
                    if name in data:
                        fields[name], sources[name] = data[name], path
        for name in META_FIELDS:
            if name not in fields:
                found = [p.name for p in places if p.is_file()]
                state = (f"{' and '.join(found)} {'exist' if len(found) > 1 else 'exists'} without it" if found
                         else "neither file exists")
                raise DatasetError(ref.scene_dir, f"field {name!r} is in neither {places[0].name} nor "
                                                  f"{places[1].name} of this folder ({state})", name)
        return fields, sources

    def load(self, ref: FrameRef) -> FolderFrame:
        """Read and validate one frame.

        Raises
        ------
        DatasetError
            A missing or malformed image or JSON field; an image whose size differs from the
            colour image's; an instance listed in the JSON whose id is not in the label image.
        """
        fields, sources = self.metadata(ref)
        K = parse_intrinsics(fields["K"], sources["K"])
        unit = parse_depth_unit(fields["depth_unit"], sources["depth_unit"])
        categories, skipped = parse_instances(fields["instances"], sources["instances"])

        color_path = ref.scene_dir / f"{ref.frame_id}{COLOR_SUFFIX}"
        depth_path = ref.scene_dir / f"{ref.frame_id}{DEPTH_SUFFIX}"
        label_path = ref.scene_dir / f"{ref.frame_id}{LABEL_SUFFIX}"
        rgb = imageio.read_color(color_path)
        depth = imageio.read_depth(depth_path, unit)
        label = imageio.read_label(label_path)
        for path, image in ((depth_path, depth), (label_path, label)):
            if image.shape[:2] != rgb.shape[:2]:
                raise DatasetError(
                    path,
                    f"size {image.shape[1]}x{image.shape[0]} differs from the colour image's "
                    f"{rgb.shape[1]}x{rgb.shape[0]} ({color_path.name})",
                )
        present = set(np.unique(label).tolist())
        absent = [i for i in categories if i not in present]
        if absent:
            raise DatasetError(
                label_path, f"instance id(s) {absent} of {sources['instances'].name} have no pixel (empty mask)"
            )
        return FolderFrame(ref.key, rgb, depth, label, K, unit, categories, tuple(skipped))
