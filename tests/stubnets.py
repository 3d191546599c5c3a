"""Stand-in nets of the export tests (imports torch: import it after ``pytest.importorskip("torch")``)."""

import torch


class PassThroughStage1(torch.nn.Module):
    """Stage 1's interface (rgb, depth) -> (depth, normals) with nothing to trace, for tests whose
    subject is not the stage-1 graph: its export takes about a second, a Stage1Net's several."""

    def forward(self, rgb, depth):
        return depth, rgb
