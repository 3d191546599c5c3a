"""The runtime must stay torch-free: importing it, and using it, pulls in no torch, scipy or matplotlib."""

import json
import subprocess
import sys

FORBIDDEN = ("torch", "scipy", "matplotlib")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        check=True, capture_output=True, text=True,
    ).stdout
    return set(json.loads(out.strip().splitlines()[-1]))


def _top(mods: set[str]) -> set[str]:
    return {m.split(".")[0] for m in mods}


def test_import_pulls_no_heavy_framework():
    top = _top(_modules_after("import transnet_infer"))
    assert not top & set(FORBIDDEN), top & set(FORBIDDEN)
    # opencv and onnxruntime are loaded on first use, not at import.
    assert "onnxruntime" not in top and "cv2" not in top


def test_estimating_pulls_no_heavy_framework():
    code = (
        "import numpy as np\n"
        "from transnet_infer import Estimator\n"
        "est = Estimator()\n"
        "rgb = np.full((48, 64, 3), 120, np.uint8); depth = np.full((48, 64), 0.7, np.float32)\n"
        "mask = np.zeros((48, 64), bool); mask[10:30, 20:40] = True\n"
        "K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])\n"
        "r = est.estimate(rgb, depth, K, mask, ['bottle'])\n"
        "assert len(r.instances) == 1\n"
    )
    top = _top(_modules_after(code))
    assert not top & set(FORBIDDEN), top & set(FORBIDDEN)
