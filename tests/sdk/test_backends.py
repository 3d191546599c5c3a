"""The backend and precision choice: defaults, errors naming the argument, agreement, memory, info.

The reliability tests (bad input, threads, tampered folders) run on every backend through
tests/backends.py; this file checks what is particular to the choice itself.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys

import numpy as np
import pytest
from backends import BACKENDS, RUNTIMES, SKIP_BF16, SKIP_OPENVINO

from transnet_infer import Estimator, InputError, ModelError, backends
from transnet_infer.cli.info import gather
from transnet_infer.models import ModelSet, sha256_bytes

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def frame(i: int, n: int):
    """A frame with ``n`` instances (1..6) whose colours and depths depend on ``i``."""
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    label = np.zeros((H, W), np.int32)
    for k in range(n):
        r, c = divmod(k, 3)
        label[10 + 55 * r : 50 + 55 * r, 10 + 50 * c : 50 + 50 * c] = k + 1
    cats = {k + 1: ("bottle", "bowl", "container", "tableware", "water_cup", "wine_cup")[(i + k) % 6] for k in range(n)}
    return rgb, depth, K, label, cats


def test_default_is_onnxruntime_fp32_and_never_imports_openvino():
    code = (
        "import sys, transnet_infer; from transnet_infer import Estimator; e = Estimator(); "
        "print(e.backend, e.precision, 'openvino' in sys.modules, sorted(e.stages))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["onnxruntime", "fp32", "False", "['handle',", "'stage1',", "'stage2']"]


def test_onnxruntime_pool_threads_never_spin():
    # Spinning pools took 2.35x their idle frame time beside one busy process (docs/PERFORMANCE.md):
    # every session of the default backend must wait for work asleep.
    for graph in Estimator()._models._graphs.values():
        opts = graph._session.get_session_options()
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
        assert opts.get_session_config_entry("session.force_spinning_stop") == "1"


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"precision": "bf16"}, "precision"),
        ({"precision": "fp16"}, "precision"),
        ({"backend": "tensorrt"}, "backend"),
        ({"backend": "openvino", "providers": ["CPUExecutionProvider"]}, "providers"),
    ],
    ids=["bf16-on-onnxruntime", "unknown-precision", "unknown-backend", "providers-on-openvino"],
)
def test_combinations_that_cannot_run_name_the_argument(kwargs, argument):
    with pytest.raises(InputError) as info:
        Estimator(**kwargs)
    assert info.value.argument == argument, str(info.value)


@pytest.mark.parametrize("backend", BACKENDS)
def test_int8_without_its_graph_says_so(backend):
    with pytest.raises(ModelError, match="precision 'int8' needs a 'stage1_int8' graph"):
        Estimator(backend=backend, precision="int8")


def test_openvino_missing_names_the_extra():
    # None in sys.modules makes `import openvino` fail as if the package were not installed.
    code = (
        "import sys; sys.modules['openvino'] = None\n"
        "from transnet_infer import Estimator, MissingDependencyError\n"
        "try:\n    Estimator(backend='openvino')\nexcept MissingDependencyError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "backend='openvino' needs the 'openvino' package: pip install 'transnet-infer[openvino]'" in out


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_hashed_bytes_are_the_compiled_bytes(backend, monkeypatch):
    seen = []
    compile_graph = backends.compile_graph

    def recording(name, data, path, *args):
        seen.append((path.name, sha256_bytes(data)))
        return compile_graph(name, data, path, *args)

    monkeypatch.setattr(backends, "compile_graph", recording)
    ms = ModelSet(backend=backend)
    assert dict(seen) == {ms.manifest.stage1.file: ms.manifest.stage1.sha256,
                          ms.manifest.stage2.file: ms.manifest.stage2.sha256,
                          ms.manifest.handle.graph.file: ms.manifest.handle.graph.sha256}


@pytest.mark.parametrize("runtime", RUNTIMES[1:])
def test_openvino_agrees_with_onnxruntime(runtime):
    """fp32 to float rounding; bf16 (8 bits of mantissa) to what the accuracy study allows."""
    backend, precision = runtime
    ref, other = Estimator(threads=1), Estimator(threads=1, backend=backend, precision=precision)
    assert {s["precision"] for s in other.stages.values()} == {precision}
    assert other.backend == "openvino" and other.device.startswith("CPU")
    tol_t, tol_cos = (1e-5, 1 - 1e-6) if precision == "fp32" else (0.02, 0.98)
    for i in range(3):
        a, b = ref.estimate(*frame(i, 3)), other.estimate(*frame(i, 3))
        assert [e.object_id for e in a.instances] == [e.object_id for e in b.instances]
        for ea, eb in zip(a.instances, b.instances, strict=True):
            assert np.abs(ea.t - eb.t).max() < tol_t
            assert ea.R[:, 2] @ eb.R[:, 2] > tol_cos
            assert np.abs(ea.size - eb.size).max() < tol_t


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_memory_stays_bounded_over_many_calls(runtime):
    """Frames of 1 to 6 instances in turn: after a warm-up (every batch size seen), RSS stops growing."""
    backend, precision = runtime
    est = Estimator(threads=1, backend=backend, precision=precision)
    frames = [frame(i, 1 + i) for i in range(6)]

    def rss_mib() -> float:
        # Current RSS from /proc (ru_maxrss is a peak and would hide a leak's slope).
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    # Two cycles of warm-up: onnxruntime's arena extends itself in steps over the first large batches.
    for f in frames * 2:
        est.estimate(*f)
    warm = rss_mib()
    for f in frames * 3:
        est.estimate(*f)
    assert rss_mib() <= warm * 1.05 + 10, f"RSS grew from {warm:.0f} MiB to {rss_mib():.0f} MiB"


def test_info_reports_cpu_pairs_and_what_runs():
    info = json.loads(json.dumps(gather(None, None)))
    assert info["problems"] == []
    assert info["runtime"]["backend"] == "onnxruntime" and info["runtime"]["precision"] == "fp32"
    assert set(info["available"]) == set(backends.BACKENDS)
    assert info["available"]["onnxruntime"]["fp32"] == "yes"
    assert info["available"]["onnxruntime"]["bf16"] != "yes"
    flags = backends.cpu_flags()
    assert info["cpu"]["flags"] == flags
    assert flags is None or set(flags) == set(backends.CPU_FLAGS)


def test_info_names_a_pair_that_cannot_run():
    info = gather(None, None, backend="onnxruntime", precision="bf16")
    assert info["runtime"] is None and info["problems"] and info["problems"][0].startswith("precision:")


@SKIP_OPENVINO
def test_openvino_compiles_each_shape_once_and_keeps_a_bounded_number(monkeypatch):
    from transnet_infer.backends import openvino

    monkeypatch.setattr(openvino, "MAX_SHAPES", 3)
    est = Estimator(threads=1, backend="openvino", precision="fp32")
    graph = est._models._graphs["stage1"]
    assert len(graph._shapes) == 1  # one instance, compiled when loaded
    first = est.estimate(*frame(0, 2))
    compiled = graph._compiled_for({"rgb": (2, 3, 128, 128), "depth": (2, 1, 128, 128)})
    again = est.estimate(*frame(0, 2))  # the same compiled model: the same answers, bit for bit
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) for a, b in
               zip(again.instances, first.instances, strict=True))
    assert graph._compiled_for({"rgb": (2, 3, 128, 128), "depth": (2, 1, 128, 128)}) is compiled
    for n in (3, 4, 5):
        est.estimate(*frame(n, n))
    assert len(graph._shapes) == 3  # the least recently used shapes were dropped
    assert ((("depth", (2, 1, 128, 128)), ("rgb", (2, 3, 128, 128)))) not in graph._shapes
    # A static-shape compile answers as the dynamic graph does (the agreement test's tolerance).
    ref = Estimator(threads=1)
    for a, b in zip(ref.estimate(*frame(0, 2)).instances, first.instances, strict=True):
        assert np.abs(a.t - b.t).max() < 1e-5 and a.R[:, 2] @ b.R[:, 2] > 1 - 1e-6


def _centring_graph(n: int):
    """rays (1, n, 3) -> [(rays - their mean) / their RMS spread, the mean] -> a learned layer, as an
    OpenVINO model: the structure of stage 2's ray normalisation in front of its first MatMul
    (export/nets/point_inputs.py), whose output keeps the centred rays."""
    import openvino as ov
    import openvino.opset13 as ops

    rays = ops.parameter([1, n, 3], np.float32, name="rays")
    mean = ops.reduce_mean(rays, np.array([1]), keep_dims=True)
    centred = ops.subtract(rays, mean)
    spread = ops.sqrt(ops.reduce_mean(ops.reduce_sum(ops.multiply(centred, centred), np.array([2]), keep_dims=True),
                                      np.array([1]), keep_dims=True))
    features = ops.concat([ops.divide(centred, spread), ops.broadcast(mean, np.array([1, n, 3]))], 2)
    weights = np.concatenate([np.eye(3), np.zeros((3, 3))]).astype(np.float32)
    return ov.Model([ops.matmul(features, ops.constant(weights), False, False)], [rays], "centring")


@SKIP_OPENVINO
def test_input_side_is_what_no_learned_layer_feeds():
    from transnet_infer.backends import openvino

    model = _centring_graph(8)
    kinds = {op.get_friendly_name(): op.get_type_name() for op in model.get_ordered_ops()}
    side = openvino.input_side(model)
    assert {kinds[name] for name in side} == {"ReduceMean", "Subtract", "Multiply", "ReduceSum", "Sqrt", "Divide",
                                              "Broadcast", "Concat"}
    assert "MatMul" not in {kinds[name] for name in side}
    # Of the shipped graphs: stage 2's normalisation is its input side, and nothing after a MatMul is.
    est = Estimator(threads=1, backend="openvino", precision="fp32")
    stage2 = est._models._graphs["stage2"]._model
    side = openvino.input_side(stage2)
    ops_by_name = {op.get_friendly_name(): op for op in stage2.get_ordered_ops()}
    assert {ops_by_name[name].get_type_name() for name in side} >= {"Subtract", "ReduceMean", "Divide", "Log"}
    assert not {ops_by_name[name].get_type_name() for name in side} & {"MatMul", "Softmax", "MVN"}


@SKIP_OPENVINO
@SKIP_BF16
def test_bf16_keeps_the_arithmetic_on_the_inputs_in_fp32():
    """Unit rays spread by half a hundredth: bf16 (8-bit mantissa, steps of 2**-8 near 1) rounds
    their centring to noise of the size of the spread; with the input side in fp32 only the
    learned layer rounds, to bf16's relative 2**-8, against a float64 reference."""
    from transnet_infer.backends import openvino

    rng = np.random.default_rng(0)
    n = 256
    d = np.concatenate([rng.normal(0.1, 0.005, (n, 2)), np.ones((n, 1))], axis=1)
    rays = (d / np.linalg.norm(d, axis=1, keepdims=True))[None].astype(np.float32)
    c = rays.astype(np.float64) - rays.mean(axis=1, keepdims=True, dtype=np.float64)
    want = c / np.sqrt((c * c).sum(axis=2, keepdims=True).mean(axis=1, keepdims=True))

    def error(model) -> float:
        compiled = openvino.core().compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "bf16"})
        got = compiled({"rays": rays})[compiled.outputs[0]]
        return float(np.abs(got - want).max() / np.abs(want).max())

    model = _centring_graph(n)
    assert error(model) > 0.05  # the failure this guards against, as plain bf16 has it
    kept = openvino.keep_fp32(model, openvino.input_side(model))
    assert error(kept) < 2 * 2.0**-8
    precisions = {op.get_rt_info()["originalLayersNames"].astype(str): op.get_rt_info()["runtimePrecision"].astype(str)
                  for op in openvino.core().compile_model(kept, "CPU", {"INFERENCE_PRECISION_HINT": "bf16"})
                  .get_runtime_model().get_ordered_ops()}
    assert any(p == "bf16" for p in precisions.values())  # the learned layer still runs in bf16


@SKIP_OPENVINO
@SKIP_BF16
def test_the_bf16_estimator_runs_stage_2s_normalisation_in_fp32():
    from transnet_infer.backends import openvino

    est = Estimator(threads=1, backend="openvino", precision="bf16")
    graph = est._models._graphs["stage2"]
    side = openvino.input_side(graph._model)
    compiled = graph._compiled_for({"points": (2, 64, 10), "xyz": (2, 64, 3), "category": (2, 6)}).compiled
    pure = {}
    for op in compiled.get_runtime_model().get_ordered_ops():
        names = set(op.get_rt_info()["originalLayersNames"].astype(str).split(","))
        if names and names <= side:
            pure[op.get_rt_info()["layerType"].astype(str)] = op.get_rt_info()["runtimePrecision"].astype(str)
    # The centring (a fused subgraph) and the reductions of the spreads run in fp32.
    assert pure.get("Subgraph") == "f32" and pure.get("Reduce") == "f32"
    assert est.stages["stage2"]["precision"] == "bf16"
