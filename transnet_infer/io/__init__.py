"""Dataset readers (docs/SPEC.md §3.1). The ClearPose layout serves real ClearPose and generated data; the
generic folder layout (docs/CLI.md) serves captures without pose annotations.

Importing this package does not import scipy; reading a .mat file does (the ``data`` extra).
"""

from .clearpose import (
    ClearPoseDataset,
    Frame,
    Instance,
    box_centred_translation,
    category_mean_sizes,
    find_dataset_root,
    mesh_path,
    read_objects_csv,
)
from .folder import FolderDataset, FolderFrame, FolderFrameRef
from .frames import FrameRef
from .meshes import load_obj_vertices, mesh_box

__all__ = [
    "ClearPoseDataset",
    "FolderDataset",
    "FolderFrame",
    "FolderFrameRef",
    "Frame",
    "FrameRef",
    "Instance",
    "box_centred_translation",
    "category_mean_sizes",
    "find_dataset_root",
    "load_obj_vertices",
    "mesh_box",
    "mesh_path",
    "read_objects_csv",
]
