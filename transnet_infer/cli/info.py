"""``transnet-infer info``: versions, the model folder, its files and hashes, the manifest, providers."""

from __future__ import annotations

import json
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import EXIT_FAILED, EXIT_OK, TransNetError


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except ImportError:
        return "not installed"


def gather(models: Path | None, providers: Sequence[str] | None) -> dict[str, Any]:
    """Everything ``info`` prints, as a dictionary; ``problems`` lists what is wrong."""
    import onnxruntime as ort

    from ..models import GRAPH_ENTRIES, MANIFEST_NAME, default_model_dir, load_manifest, sha256_file

    info: dict[str, Any] = {
        "versions": {"transnet-infer": __version__, "python": platform.python_version(), "numpy": _version("numpy"),
                     "opencv": _version("cv2"), "onnxruntime": ort.__version__},
        "providers": {"available": ort.get_available_providers(), "active": None},
        "problems": [],
    }
    try:
        folder = Path(models) if models is not None else default_model_dir()
        info["model_dir"] = str(folder)
        manifest = load_manifest(folder)
    except TransNetError as exc:
        info["problems"].append(str(exc))
        return info
    files = [{"file": MANIFEST_NAME, "bytes": (folder / MANIFEST_NAME).stat().st_size,
              "sha256": sha256_file(folder / MANIFEST_NAME), "expected": None}]
    for stage in GRAPH_ENTRIES:
        spec = getattr(manifest, stage)
        if spec is None:  # the optional int8 graph
            continue
        path = folder / spec.file
        entry = {"entry": stage, "file": spec.file, "bytes": None, "sha256": None, "expected": spec.sha256}
        if path.is_file():
            entry["bytes"], entry["sha256"] = path.stat().st_size, sha256_file(path)
            if entry["sha256"] != spec.sha256:
                info["problems"].append(f"{path}: sha256 does not match the manifest")
        else:
            info["problems"].append(f"{path}: missing")
        files.append(entry)
    info["files"] = files
    info["manifest"] = {
        "format_version": manifest.format_version,
        "patch_size": manifest.patch_size,
        "num_points": manifest.num_points,
        "crop_scale": manifest.crop_scale,
        "depth_norm": dict(manifest.depth_norm.__dict__),
        "categories": [{"id": c.id, "name": c.name, "symmetry": c.symmetry, "mean_size": list(c.mean_size)}
                       for c in manifest.categories],
        "provenance": dict(manifest.provenance),
    }
    try:
        from ..models import ModelSet

        info["providers"]["active"] = list(ModelSet(folder, providers=providers).providers)
    except TransNetError as exc:
        info["problems"].append(str(exc))
    return info


def _text(info: dict[str, Any]) -> str:
    lines = ["versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items())]
    lines.append(f"model folder: {info.get('model_dir', '(none found)')}")
    for f in info.get("files", ()):
        state = "" if f["expected"] is None else ("  ok" if f["sha256"] == f["expected"] else "  MISMATCH")
        size = "missing" if f["bytes"] is None else f"{f['bytes']} bytes"
        lines.append(f"  {f['file']}: {size}, sha256 {f['sha256']}{state}")
    m = info.get("manifest")
    if m:
        lines.append(f"manifest: format {m['format_version']}, patch {m['patch_size']} px, {m['num_points']} points, "
                     f"crop scale {m['crop_scale']}, depth range {m['depth_norm']['range_min']}-"
                     f"{m['depth_norm']['range_max']} m")
        for c in m["categories"]:
            size = " x ".join(f"{s:.3f}" for s in c["mean_size"])
            lines.append(f"  {c['id']} {c['name']:<10} {c['symmetry']:<9} mean size {size} m")
        p = m["provenance"]
        lines.append("  provenance: " + ", ".join(f"{k}={p[k]}" for k in ("trained", "data_seed", "data") if k in p))
        if "command" in p:
            lines.append(f"  command: {p['command']}")
    lines.append(f"providers available: {', '.join(info['providers']['available'])}")
    lines.append(f"providers active: {', '.join(info['providers']['active'] or ['(models not loaded)'])}")
    lines += [f"problem: {p}" for p in info["problems"]]
    return "\n".join(lines)


def run_info(models: Path | None, providers: Sequence[str] | None, as_json: bool = False) -> int:
    """Print the info; exit 1 when the models cannot be used."""
    info = gather(models, providers)
    print(json.dumps(info, indent=1) if as_json else _text(info), file=sys.stdout)
    return EXIT_FAILED if info["problems"] else EXIT_OK
