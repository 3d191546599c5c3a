"""Networks of both TransNet stages (torch).

``Stage1Net`` wraps ``DepthNet`` and ``NormalNet`` into the one stage-1 graph. Stage 2 is a
``Stage2Net``: the shared decoders behind one of the embeddings of ``STAGE2_NETS``,
``PointformerNet`` (the default) or ``GCN3DNet``. Each network keeps its constructor arguments in
``.config`` so that a checkpoint can rebuild it (``stage2_from_config`` for stage 2).
"""

from export.nets.depth import DepthNet
from export.nets.gcn import GCN3DNet
from export.nets.normals import NormalNet, safe_normalize
from export.nets.pointformer import PointformerNet
from export.nets.stage1 import STAGE1_INPUTS, STAGE1_OUTPUTS, Stage1Net
from export.nets.stage2 import STAGE2_INPUTS, STAGE2_OUTPUTS, Stage2Net
from transnet_infer.errors import InputError

STAGE2_NETS: dict[str, type[Stage2Net]] = {"pointformer": PointformerNet, "gcn": GCN3DNet}


def stage2_from_config(config: dict) -> Stage2Net:
    """Rebuild a stage-2 net from its ``.config``; a config without ``embedding`` (every checkpoint
    written before there was a choice) is a ``PointformerNet``'s."""
    embedding = config.get("embedding", "pointformer")
    if embedding not in STAGE2_NETS:
        raise InputError("embedding", f"must be one of {sorted(STAGE2_NETS)}, got {embedding!r}")
    return STAGE2_NETS[embedding].from_config(config)


__all__ = [
    "STAGE1_INPUTS",
    "STAGE1_OUTPUTS",
    "STAGE2_INPUTS",
    "STAGE2_NETS",
    "STAGE2_OUTPUTS",
    "DepthNet",
    "GCN3DNet",
    "NormalNet",
    "PointformerNet",
    "Stage1Net",
    "Stage2Net",
    "safe_normalize",
    "stage2_from_config",
]
