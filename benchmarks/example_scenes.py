"""Inputs of the batch benchmarks: ClearPose-layout roots made of copies of the bundled example scene."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "synthetic_scene"
EXAMPLE_SCENE = EXAMPLE / "test" / "scene_00000"


def example_root(root: Path, scenes: int) -> Path:
    """A ClearPose-layout root of ``scenes`` copies of the example scene (3 frames each).

    Each copy is a real folder of hard links (copies where links fail): the input walker folds
    symbolic links to one folder together as aliases, which would leave one scene.
    """
    root.mkdir(parents=True)
    for name in ("objects.csv", "model"):
        (root / name).symlink_to(EXAMPLE / name)
    for i in range(scenes):
        scene = root / "test" / f"scene_{i:05d}"
        scene.mkdir(parents=True)
        for file in EXAMPLE_SCENE.iterdir():
            try:
                os.link(file, scene / file.name)
            except OSError:  # another file system, or no hard links there
                shutil.copy2(file, scene / file.name)
    return root
