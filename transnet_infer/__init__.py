"""transnet-infer: 6D pose and size of transparent objects from one RGB-D image, on CPU, without torch.

    >>> from transnet_infer import Estimator
    >>> est = Estimator()
    >>> result = est.estimate(rgb, depth, K, label, {3: "water_cup"}, depth_unit=0.001)

Heavy modules (opencv, onnxruntime) are imported when first used, so that ``import
transnet_infer`` stays cheap.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

from .errors import DatasetError, InputError, MissingDependencyError, ModelError, OutputError, TransNetError

__version__ = "0.1.0"

_LAZY = {
    "Estimator": "estimator",
    "FrameEstimate": "results",
    "InstanceEstimate": "results",
    "SkippedInstance": "results",
    "rotation_from_axes": "pipeline.rotation",
    "Manifest": "models",
    "default_model_dir": "models",
}

__all__ = [
    "DatasetError",
    "Estimator",
    "FrameEstimate",
    "InputError",
    "InstanceEstimate",
    "Manifest",
    "MissingDependencyError",
    "ModelError",
    "OutputError",
    "SkippedInstance",
    "TransNetError",
    "__version__",
    "default_model_dir",
    "rotation_from_axes",
]

if TYPE_CHECKING:
    from .estimator import Estimator
    from .models import Manifest, default_model_dir
    from .pipeline.rotation import rotation_from_axes
    from .results import FrameEstimate, InstanceEstimate, SkippedInstance


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'transnet_infer' has no attribute {name!r}")
