"""``transnet-infer info``: versions, the CPU's matrix engines, the model folder with its files and
hashes, the manifest, the backend and precision pairs that can run, and what runs."""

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


def _distribution(name: str) -> str:
    """A package's installed version without importing it (OpenVINO takes 0.2 s to import)."""
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or None


def gather(
    models: Path | None, providers: Sequence[str] | None, backend: str = "onnxruntime", precision: str = "fp32"
) -> dict[str, Any]:
    """Everything ``info`` prints, as a dictionary; ``problems`` lists what is wrong.

    ``backend`` and ``precision`` are what ``runtime`` loads and describes (the Estimator's defaults
    unless given).
    """
    import onnxruntime as ort

    from ..backends import available_pairs, cpu_flags
    from ..models import GRAPH_ENTRIES, MANIFEST_NAME, default_model_dir, load_manifest, sha256_file

    info: dict[str, Any] = {
        "versions": {"transnet-infer": __version__, "python": platform.python_version(), "numpy": _version("numpy"),
                     "opencv": _version("cv2"), "onnxruntime": ort.__version__, "openvino": _distribution("openvino")},
        # None where /proc/cpuinfo cannot be read (not Linux): the pairs below still say what runs.
        "cpu": {"model": _cpu_model(), "flags": cpu_flags()},
        "providers": {"available": ort.get_available_providers(), "active": None},
        "runtime": None,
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
        if getattr(manifest, stage) is None:  # an optional graph (int8 stage 1, handle)
            continue
        spec = manifest.graph(stage)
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
        "categories": [{"id": c.id, "name": c.name, "symmetry": c.symmetry, "mean_size": list(c.mean_size),
                        "x_axis": "silhouette" if manifest.handle and c.name in manifest.handle.categories
                        else c.x_axis}
                       for c in manifest.categories],
        "provenance": dict(manifest.provenance),
    }
    info["available"] = available_pairs(manifest.stage1_int8 is not None)
    try:
        from ..models import ModelSet

        ms = ModelSet(folder, providers=providers, backend=backend, precision=precision)
    except TransNetError as exc:
        info["problems"].append(str(exc))
        return info
    info["providers"]["active"] = list(ms.providers) or None
    info["runtime"] = {"backend": ms.backend, "precision": ms.precision, "device": ms.device, "stages": ms.stages}
    return info


def _text(info: dict[str, Any]) -> str:
    lines = ["versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items())]
    cpu = info["cpu"]
    flags = cpu["flags"]
    have = "unknown (no /proc/cpuinfo)" if flags is None else (" ".join(f for f, on in flags.items() if on) or "none")
    lines.append(f"cpu: {cpu['model'] or 'unknown'}; matrix-engine flags: {have}")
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
            x = f", x from the {c['x_axis']}" if c["x_axis"] != "network" else ""
            lines.append(f"  {c['id']} {c['name']:<10} {c['symmetry']:<9} mean size {size} m{x}")
        p = m["provenance"]
        lines.append("  provenance: " + ", ".join(f"{k}={p[k]}" for k in ("trained", "data_seed", "data") if k in p))
        if "command" in p:
            lines.append(f"  command: {p['command']}")
    lines.append(f"providers available: {', '.join(info['providers']['available'])}")
    for backend, pairs in info.get("available", {}).items():
        lines.append(f"  {backend}: " + "; ".join(f"{p} {why}" for p, why in pairs.items()))
    rt = info["runtime"]
    if rt is None:
        lines.append("runs: (models not loaded)")
    else:
        stages = ", ".join(f"{k} {v['graph']} in {v['precision']}" for k, v in rt["stages"].items())
        lines.append(f"runs: backend {rt['backend']}, precision {rt['precision']}, device {rt['device']}: {stages}")
    lines += [f"problem: {p}" for p in info["problems"]]
    return "\n".join(lines)


def run_info(
    models: Path | None,
    providers: Sequence[str] | None,
    as_json: bool = False,
    backend: str = "onnxruntime",
    precision: str = "fp32",
) -> int:
    """Print the info; exit 1 when the models cannot be used (with this backend and precision)."""
    info = gather(models, providers, backend, precision)
    print(json.dumps(info, indent=1) if as_json else _text(info), file=sys.stdout)
    return EXIT_FAILED if info["problems"] else EXIT_OK
