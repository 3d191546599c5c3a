"""Dataset readers. The ClearPose layout (SPEC 3) serves real ClearPose and generated data.

Importing this package does not import scipy; reading a .mat file does (the ``data`` extra).
"""

from .clearpose import (
    ClearPoseDataset,
    Frame,
    FrameRef,
    Instance,
    box_centred_translation,
    category_mean_sizes,
    find_dataset_root,
    mesh_path,
    read_objects_csv,
)
from .meshes import load_obj_vertices, mesh_box

__all__ = [
    "ClearPoseDataset",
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
