"""One Estimator shared by threads gives, bit for bit, the answers of a sequential run.

The Estimator's docstring promises that one instance may be shared by any number of threads
(no state between calls; onnxruntime sessions allow concurrent ``run``, OpenVINO gives each
thread an infer request of its own); on every backend and precision (tests/backends.py). Eight threads each run
a different frame many times, started together by a barrier so that their onnxruntime calls
overlap, and every answer must equal the sequential one exactly (``predict --workers 2`` against
``--workers 1`` is tests/test_cli.py's). ``TRANSNET_THREAD_REPEATS`` sets the repetitions per
thread (tools/reliability_campaign.py runs 50).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from backends import RUNTIMES

from transnet_infer import Estimator

THREADS = 8
REPEATS = int(os.environ.get("TRANSNET_THREAD_REPEATS", "3"))
H, W = 96, 128
K = np.array([[120.0, 0.0, 63.5], [0.0, 120.0, 47.5], [0.0, 0.0, 1.0]])
CATEGORIES = ("bottle", "bowl", "container", "tableware", "water_cup", "wine_cup")


def make_frame(i: int):
    """Frame i: its own colours, depth and two or three instances (one without any depth)."""
    rng = np.random.default_rng(100 + i)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.6, 1.2, (H, W)).astype(np.float32)
    label = np.zeros((H, W), np.int32)
    label[10 + i : 40 + i, 10:50] = 1
    label[50:90, 60 + i : 110] = 2
    cats = {1: CATEGORIES[i % 6], 2: CATEGORIES[(i + 3) % 6]}
    if i % 2:
        label[80:95, 5:20] = 3
        depth[label == 3] = 0.0  # a transparent object the sensor misses entirely
        cats[3] = "wine_cup"
    return rgb, depth, K, label, cats


def fingerprint(result) -> tuple:
    """Everything an estimate answers, as exact bytes (timings aside)."""
    return tuple((e.object_id, e.category, e.R.tobytes(), e.t.tobytes(), e.size.tobytes(),
                  e.z_confidence, e.x_confidence) for e in result.instances) + tuple(result.skipped)


@pytest.fixture(scope="module", params=RUNTIMES)
def shared(request) -> Estimator:
    backend, precision = request.param
    # The backend's default intra-op threads: concurrent runs share its pool.
    return Estimator(backend=backend, precision=precision)


def test_threads_sharing_one_estimator_match_a_sequential_run_bit_for_bit(shared):
    frames = [make_frame(i) for i in range(THREADS)]
    expected = [fingerprint(shared.estimate(*f)) for f in frames]
    assert all(len(e) >= 2 for e in expected)
    barrier = threading.Barrier(THREADS)

    def worker(i: int) -> list[tuple]:
        barrier.wait()
        return [fingerprint(shared.estimate(*frames[i])) for _ in range(REPEATS)]

    with ThreadPoolExecutor(THREADS) as pool:
        got = list(pool.map(worker, range(THREADS)))
    for i in range(THREADS):
        mismatches = sum(g != expected[i] for g in got[i])
        assert mismatches == 0, f"frame {i}: {mismatches} of {REPEATS} concurrent answers differ from sequential"


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_threads_with_different_frames_and_chunking_do_not_mix_instances(runtime):
    """Chunked graph calls from several threads: each thread gets back its own instances, in its order."""
    backend, precision = runtime
    est = Estimator(chunk_size=1, threads=1, backend=backend, precision=precision)
    frames = [make_frame(i) for i in range(4)]
    expected = [fingerprint(est.estimate(*f)) for f in frames]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda f: fingerprint(est.estimate(*f)), frames * 2))
    assert got == expected * 2
