"""The CLI's inputs: a ClearPose-layout dataset (root, set or scene) or a generic folder, behind one API."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError


@dataclass(frozen=True, eq=False)
class FrameInput:
    """What ``predict`` needs of one frame, whatever the layout.

    Attributes
    ----------
    key : str
        The frame key of predictions.jsonl.
    rgb, depth, K, label : ndarray
        Colour (RGB uint8), depth (float32 metres, 0 = invalid), intrinsics, instance ids.
    categories : dict[int, str]
        Instance id -> category name, for the instances to estimate.
    skipped : tuple of dict
        Instances of the frame that are not estimated: ``{"object_id", "category", "reason"}``.
    ground_truth : tuple of dict
        ``{"object_id", "category", "R", "t", "size"}`` per annotated instance (ClearPose
        layout only; empty for a generic folder).
    """

    key: str
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    label: np.ndarray
    categories: dict[int, str]
    skipped: tuple[dict[str, Any], ...]
    ground_truth: tuple[dict[str, Any], ...]


def is_clearpose(path: Path) -> bool:
    """True when ``path`` is a ClearPose-layout root, set or scene.

    A root has objects.csv; a scene has metadata.mat or ``*-meta.mat``; a set holds such scenes.
    """
    from .clearpose import FRAME_META_SUFFIX, OBJECTS_CSV, SCENE_METADATA

    def scene(folder: Path) -> bool:
        return (folder / SCENE_METADATA).is_file() or any(folder.glob(f"*{FRAME_META_SUFFIX}"))

    if (path / OBJECTS_CSV).is_file() or scene(path):
        return True
    return any(child.is_dir() and scene(child) for child in path.iterdir())


class InputSource:
    """Frames of one input folder, detected as ClearPose layout or generic folder.

    Parameters
    ----------
    path : str or Path
        The INPUT argument.

    Attributes
    ----------
    layout : str
        ``"clearpose"`` or ``"folder"``.
    tree_notes : tuple of str
        The symbolic links to folders that were left out, loops and duplicates (io/walk.py).
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(path, "not a folder (expected a ClearPose root, set or scene, or a generic folder)")
        if is_clearpose(path):
            from .clearpose import ClearPoseDataset

            self.layout = "clearpose"
            self._dataset = ClearPoseDataset(path, load_true=False)
        else:
            from .folder import FolderDataset

            self.layout = "folder"
            self._dataset = FolderDataset(path)
        self.tree_notes = self._dataset.tree_notes
        self._refs = {ref.key: ref for ref in self._dataset.refs()}
        self._box_centres: dict[int, np.ndarray | None] = {}

    def keys(self) -> list[str]:
        """Frame keys in input order."""
        return list(self._refs)

    def model_box_centre(self, object_id: int) -> np.ndarray | None:
        """Centre of an object's mesh box in model coordinates (t_model = t_box - R c, docs/SPEC.md §1.5).

        None where no mesh is known: a generic folder, or an id that objects.csv does not list.
        DatasetError when the mesh exists in name but cannot be read.
        """
        if object_id not in self._box_centres:
            name = self._dataset.objects.get(object_id) if self.layout == "clearpose" else None
            if name is None:
                self._box_centres[object_id] = None
            else:
                from .clearpose import mesh_path
                from .meshes import mesh_box

                self._box_centres[object_id] = mesh_box(mesh_path(self._dataset.root, name))[0]
        return self._box_centres[object_id]

    def load(self, key: str) -> FrameInput:
        """Read one frame; DatasetError (naming the file) when it cannot be used."""
        frame = self._dataset.load(self._refs[key])
        skipped = tuple({"object_id": i, "category": None, "reason": reason} for i, _, reason in frame.skipped)
        if self.layout == "folder":
            return FrameInput(frame.key, frame.rgb, frame.depth, frame.K, frame.label, dict(frame.categories),
                              skipped, ())
        truth = tuple(
            {"object_id": inst.object_id, "category": inst.category, "R": inst.R, "t": inst.t, "size": inst.size}
            for inst in frame.instances
        )
        categories = {inst.object_id: inst.category for inst in frame.instances}
        return FrameInput(frame.key, frame.rgb, frame.depth, frame.K, frame.label, categories, skipped, truth)
