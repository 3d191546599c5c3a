"""Networks of both TransNet stages (torch).

``Stage1Net`` wraps ``DepthNet`` and ``NormalNet`` into the one stage-1 graph; ``PointformerNet``
is stage 2. Each network keeps its constructor arguments in ``.config`` so that a checkpoint can
rebuild it.
"""

from export.nets.depth import DepthNet
from export.nets.normals import NormalNet, safe_normalize
from export.nets.pointformer import STAGE2_INPUTS, STAGE2_OUTPUTS, PointformerNet
from export.nets.stage1 import STAGE1_INPUTS, STAGE1_OUTPUTS, Stage1Net

__all__ = [
    "STAGE1_INPUTS",
    "STAGE1_OUTPUTS",
    "STAGE2_INPUTS",
    "STAGE2_OUTPUTS",
    "DepthNet",
    "NormalNet",
    "PointformerNet",
    "Stage1Net",
    "safe_normalize",
]
