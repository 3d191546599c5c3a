"""Where a frame is, for every dataset layout: one reference type, nothing read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class FrameRef:
    """Where a frame is: its key, its folder (the scene, or a generic frame folder) and its id."""

    key: str
    scene_dir: Path
    frame_id: str
