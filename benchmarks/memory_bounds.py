"""Peak memory and time of one Estimator.estimate call by frame size, instance count and chunk size.

Each configuration runs in a fresh subprocess, which reports its peak resident set size
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) after building the inputs and after the call, so
one run cannot inherit another's onnxruntime arena. Prints a Markdown table (docs/RELIABILITY.md).

    python benchmarks/memory_bounds.py                  # the table of docs/RELIABILITY.md
    python benchmarks/memory_bounds.py --config 4320x7680:60:16
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT = ["480x640:60:1", "480x640:60:4", "480x640:60:16", "480x640:60:64", "2160x3840:60:16", "4320x7680:4:16",
           "4320x7680:60:16"]

CHILD = r"""
import json, resource, sys, time
import numpy as np
from transnet_infer import Estimator

h, w, n, chunk = (int(x) for x in sys.argv[1:5])
est = Estimator(threads=int(sys.argv[5]), chunk_size=chunk)
rng = np.random.default_rng(0)
rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
depth = rng.uniform(0.5, 1.5, (h, w)).astype(np.float32)
label = np.zeros((h, w), np.int32)
g = int(np.ceil(np.sqrt(n)))
for k in range(n):
    r, c = divmod(k, g)
    label[r * h // g + 2 : (r + 1) * h // g - 2, c * w // g + 2 : (c + 1) * w // g - 2] = k + 1
K = np.array([[w, 0.0, (w - 1) / 2], [0.0, w, (h - 1) / 2], [0.0, 0.0, 1.0]])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
result = est.estimate(rgb, depth, K, label, {k + 1: "bowl" for k in range(n)})
seconds = time.perf_counter() - t
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
ok = all(np.isfinite(e.t).all() for e in result.instances)
print(json.dumps({"estimated": len(result.instances), "skipped": len(result.skipped), "finite": ok,
                  "seconds": seconds, "rss_inputs_mb": before / 1024, "rss_peak_mb": after / 1024}))
"""


def measure(h: int, w: int, n: int, chunk: int, threads: int = 1) -> dict:
    """Run one configuration in a subprocess; its measurements (peak RSS in MiB, seconds)."""
    run = subprocess.run([sys.executable, "-c", CHILD, str(h), str(w), str(n), str(chunk), str(threads)],
                         capture_output=True, text=True, cwd=REPO, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", action="append", metavar="HxW:N:CHUNK", help="configurations (repeatable)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    args = parser.parse_args()
    print("| frame | instances | chunk_size | estimated | peak RSS (MiB) | of which inputs | added by estimate | s |")
    print("|---|---|---|---|---|---|---|---|")
    for config in args.config or DEFAULT:
        size, n, chunk = config.split(":")
        h, w = (int(x) for x in size.split("x"))
        m = measure(h, w, int(n), int(chunk), args.threads)
        print(f"| {w}x{h} | {n} | {chunk} | {m['estimated']}/{n} | {m['rss_peak_mb']:.0f} | {m['rss_inputs_mb']:.0f} | "
              f"{m['rss_peak_mb'] - m['rss_inputs_mb']:.0f} | {m['seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
