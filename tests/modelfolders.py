"""Helpers of the model-folder tests: a writable copy of the bundled models, manifest edits."""

import json
import shutil
from pathlib import Path

from transnet_infer.models import default_model_dir


def copy_models(dst: Path) -> Path:
    """A copy of the bundled model folder at ``dst``."""
    shutil.copytree(default_model_dir(), dst)
    return dst


def edit_manifest(folder: Path, edit) -> None:
    """Apply ``edit`` (a function of the parsed dict) to ``folder``'s manifest.json."""
    path = folder / "manifest.json"
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


def without_handle(folder: Path) -> Path:
    """The folder with no handle graph (the bundled models have one)."""
    edit_manifest(folder, lambda d: d.pop("handle", None))
    (folder / "handle.onnx").unlink(missing_ok=True)
    return folder
