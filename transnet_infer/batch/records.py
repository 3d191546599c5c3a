"""The predictions.jsonl record of one frame, as every engine makes it (docs/SPEC.md §4)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import ModelError, OutputError, TransNetError
from .output import atomic_write_png


def frame_record(source, estimator, key: str, vis: Path | None) -> dict[str, Any]:
    """The predictions.jsonl line of one frame; a failed frame gives an ``error`` line.

    ModelError and OutputError (the vis image cannot be written) are not a frame's fault and
    propagate: they stop the run.
    """
    t0 = time.perf_counter()
    try:
        frame = source.load(key)
        load_s = time.perf_counter() - t0
        result = estimator.estimate(frame.rgb, frame.depth, frame.K, frame.label, frame.categories)
        if vis is not None:
            from ..draw import draw_estimates

            atomic_write_png(vis, draw_estimates(frame.rgb, frame.K, result.instances))
    except (ModelError, OutputError):
        raise
    except (TransNetError, OSError) as exc:
        return {"frame": key, "objects": [], "error": str(exc), "error_type": type(exc).__name__}
    record = result.to_dict(frame=key)
    record["skipped"] = [*frame.skipped, *record["skipped"]]
    record["timings"] = {"load": load_s, **result.timings}
    return record
