"""The inference backends that the reliability tests run on: onnxruntime always, OpenVINO when installed."""

from __future__ import annotations

from importlib.util import find_spec

import pytest

HAVE_OPENVINO = find_spec("openvino") is not None
SKIP_OPENVINO = pytest.mark.skipif(
    not HAVE_OPENVINO, reason="backend 'openvino' needs the [openvino] extra: pip install 'transnet-infer[openvino]'"
)


def _cpu_has_bf16() -> bool:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return any(flag in f.read() for flag in (" avx512_bf16", " amx_bf16"))
    except OSError:
        return False


SKIP_BF16 = pytest.mark.skipif(not _cpu_has_bf16(), reason="precision 'bf16' needs AVX-512 BF16 or AMX-BF16")

# Each backend (at fp32), for tests of what does not depend on the precision.
BACKENDS = [pytest.param("onnxruntime", id="onnxruntime"), pytest.param("openvino", id="openvino", marks=SKIP_OPENVINO)]
# Every (backend, precision) pair that runs the shipped models, for tests of the answers.
RUNTIMES = [
    pytest.param(("onnxruntime", "fp32"), id="onnxruntime-fp32"),
    pytest.param(("openvino", "fp32"), id="openvino-fp32", marks=SKIP_OPENVINO),
    pytest.param(("openvino", "bf16"), id="openvino-bf16", marks=[SKIP_OPENVINO, SKIP_BF16]),
]
