"""The optional handle graph of a model folder: its manifest entry, its checks, and the x it gives.

The graph here is built by hand: bin scores that ignore the view (a peak at one known bin), so the
azimuth the Estimator must put the tableware's x at is known without running any of its code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx", reason="needs the 'export' extra: pip install '.[export]'")

import onnx  # noqa: E402
from backends import BACKENDS  # noqa: E402
from modelfolders import copy_models, edit_manifest, without_handle  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402

from transnet_infer import Estimator, ModelError  # noqa: E402
from transnet_infer.models import METADATA_MANIFEST_KEY, METADATA_STAGE_KEY, ModelSet, load_manifest, sha256_file  # noqa: E402
from transnet_infer.pipeline import silhouette  # noqa: E402

SIZE, BINS, PEAK_BIN, CONTAINER_PEAK = 32, 36, 7, 11
H, W = 120, 160
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


def peak(at: int, bins: int = BINS) -> np.ndarray:
    """Bin scores of a peak on bin ``at``, symmetric about it."""
    return 4.0 * np.cos(silhouette.bin_centres(bins) - silhouette.bin_centres(bins)[at])


def constant_graph(path: Path, facts: dict, stage: str = "handle", size: int = SIZE,
                   peaks: tuple[int, ...] = (PEAK_BIN,), bins: int = BINS) -> None:
    """Scores that ignore the mask: one peak (a bias) for one category; for several, view @ W with
    W's rows after the two view numbers holding each category's peak (so the one-hot picks it)."""
    one_hot = len(peaks) if len(peaks) > 1 else 0
    w_view = np.zeros((2 + one_hot, bins))
    bias = peak(peaks[0], bins) if not one_hot else np.zeros(bins)
    for c, at in enumerate(peaks if one_hot else ()):
        w_view[2 + c] = peak(at, bins)
    inits = [
        helper.make_tensor("w_mask", TensorProto.FLOAT, [size * size, bins], np.zeros(size * size * bins)),
        helper.make_tensor("w_view", TensorProto.FLOAT, [2 + one_hot, bins], w_view.astype(np.float32).ravel()),
        helper.make_tensor("b", TensorProto.FLOAT, [bins], bias.astype(np.float32)),
    ]
    nodes = [
        helper.make_node("Flatten", ["mask"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "w_mask"], ["a"]),
        helper.make_node("MatMul", ["view", "w_view"], ["c"]),
        helper.make_node("Add", ["a", "c"], ["ac"]),
        helper.make_node("Add", ["ac", "b"], ["azimuth_logits"]),
    ]
    graph = helper.make_graph(
        nodes, "handle",
        [helper.make_tensor_value_info("mask", TensorProto.FLOAT, ["n", 1, size, size]),
         helper.make_tensor_value_info("view", TensorProto.FLOAT, ["n", 2 + one_hot])],
        [helper.make_tensor_value_info("azimuth_logits", TensorProto.FLOAT, ["n", bins])], inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    helper.set_model_props(model, {METADATA_MANIFEST_KEY: json.dumps(facts), METADATA_STAGE_KEY: stage})
    onnx.save(model, str(path))


def add_handle(folder: Path, categories: tuple[str, ...] = ("tableware",), peaks: tuple[int, ...] = (PEAK_BIN,),
               bins: int = BINS, **entry) -> Path:
    facts = load_manifest(folder).facts()
    constant_graph(folder / "handle.onnx", facts, peaks=peaks, bins=bins)
    one_hot = len(categories) if len(categories) > 1 else 0

    def edit(d):
        d["handle"] = {"file": "handle.onnx", "sha256": sha256_file(folder / "handle.onnx"),
                       "inputs": {"mask": [-1, 1, SIZE, SIZE], "view": [-1, 2 + one_hot]},
                       "outputs": {"azimuth_logits": [-1, bins]}, "categories": list(categories), "fill": 0.85,
                       "supersample": 2, "length_scale": 0.1, "window": 2, "min_confidence": 0.0, **entry}

    edit_manifest(folder, edit)
    return folder


@pytest.fixture()
def with_handle(tmp_path) -> Path:
    return add_handle(copy_models(tmp_path / "models"))


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[:H, :W]
    depth = (0.8 + 0.001 * v).astype(np.float32)
    label = np.zeros((H, W), np.int32)
    label[(u - 50) ** 2 + (v - 60) ** 2 < 15**2] = 3
    label[20:50, 100:130] = 7
    depth[label == 3] = 0.0
    depth[label == 7] -= 0.05
    return rgb, depth, label


CATEGORIES = {3: "tableware", 7: "container"}


def test_the_handle_graph_is_loaded_and_listed(with_handle):
    m = load_manifest(with_handle)
    assert m.handle is not None and m.handle.categories == ("tableware",)
    assert (m.handle.size, m.handle.bins, m.handle.window) == (SIZE, BINS, 2)
    ms = ModelSet(with_handle)
    assert ms.stages["handle"]["graph"] == "handle.onnx"
    # The handle entry is a graph entry: it is not among the facts every graph repeats.
    assert "handle" not in m.facts()


@pytest.mark.parametrize("backend", BACKENDS)
def test_tableware_x_takes_the_graphs_azimuth_and_nothing_else_moves(with_handle, tmp_path, frame, backend):
    rgb, depth, label = frame
    plain_est = Estimator(without_handle(copy_models(tmp_path / "plain")), backend=backend)
    plain = plain_est.estimate(rgb, depth, K, label, CATEGORIES)
    got = Estimator(with_handle, backend=backend).estimate(rgb, depth, K, label, CATEGORIES)
    before, after = {e.object_id: e for e in plain.instances}, {e.object_id: e for e in got.instances}
    # The container is not the graph's: unchanged.
    np.testing.assert_array_equal(after[7].R, before[7].R)
    np.testing.assert_array_equal(after[7].t, before[7].t)
    e, p = after[3], before[3]
    np.testing.assert_allclose(e.R[:, 2], p.R[:, 2], atol=1e-12)
    np.testing.assert_allclose(e.t, p.t, atol=1e-12)
    # The symmetric peak is read at its bin's centre; the view looks along the centre's ray
    # (resting on the plane moves t along that ray, so the reported t has the same direction).
    frame_ = silhouette.view_frame(e.t, e.R[:, 2])
    expected = silhouette.axis_at(2 * math.pi * PEAK_BIN / BINS, frame_)
    np.testing.assert_allclose(e.R[:, 0], expected, atol=1e-6)
    assert not np.allclose(p.R[:, 0], expected, atol=1e-2)
    # Its confidence: the probability of the five bins read (float64, from the logits alone).
    b = peak(PEAK_BIN)
    p_bins = np.exp(b - b.max()) / np.exp(b - b.max()).sum()
    assert e.x_confidence == pytest.approx(p_bins[PEAK_BIN - 2 : PEAK_BIN + 3].sum(), rel=1e-5)
    assert after[7].x_confidence == before[7].x_confidence


def test_the_container_x_is_read_up_to_its_sign_from_its_own_one_hot(tmp_path, frame):
    # Two categories: each one's scores come from its slot of the one-hot, so a swapped order
    # would put each x at the other's peak.
    rgb, depth, label = frame
    plain = Estimator(without_handle(copy_models(tmp_path / "plain"))).estimate(rgb, depth, K, label, CATEGORIES)
    folder = add_handle(copy_models(tmp_path / "two"), ("tableware", "container"), (PEAK_BIN, CONTAINER_PEAK))
    assert load_manifest(folder).handle.periods == (1, 2)
    got = Estimator(folder).estimate(rgb, depth, K, label, CATEGORIES)
    before, after = {e.object_id: e for e in plain.instances}, {e.object_id: e for e in got.instances}
    for oid in (3, 7):
        np.testing.assert_allclose(after[oid].R[:, 2], before[oid].R[:, 2], atol=1e-12)
        np.testing.assert_allclose(after[oid].t, before[oid].t, atol=1e-12)
    tw, box = after[3], after[7]
    np.testing.assert_allclose(tw.R[:, 0], silhouette.axis_at(2 * math.pi * PEAK_BIN / BINS,
                                                              silhouette.view_frame(tw.t, tw.R[:, 2])), atol=1e-6)
    # The container's scores are folded onto the half circle: the azimuth read is the peak's
    # up to pi, and the sign of x is arbitrary.
    expected = silhouette.axis_at(2 * math.pi * CONTAINER_PEAK / BINS, silhouette.view_frame(box.t, box.R[:, 2]))
    assert abs(box.R[:, 0] @ expected) == pytest.approx(1.0, abs=1e-9)
    b = peak(CONTAINER_PEAK)
    p_bins = np.exp(b - b.max()) / np.exp(b - b.max()).sum()
    folded = p_bins[: BINS // 2] + p_bins[BINS // 2:]
    assert box.x_confidence == pytest.approx(folded[CONTAINER_PEAK - 2: CONTAINER_PEAK + 3].sum(), rel=1e-5)


def test_below_min_confidence_the_network_x_is_kept(tmp_path, frame):
    rgb, depth, label = frame
    plain = Estimator(without_handle(copy_models(tmp_path / "plain"))).estimate(rgb, depth, K, label, CATEGORIES)
    # The window holds well under all of the probability of this flat-ish peak.
    folder = add_handle(copy_models(tmp_path / "models"), min_confidence=0.999)
    got = Estimator(folder).estimate(rgb, depth, K, label, CATEGORIES)
    for a, b in zip(plain.instances, got.instances, strict=True):
        np.testing.assert_array_equal(a.R, b.R)


def test_the_centre_moves_along_the_x_read(tmp_path, frame):
    # Without the support plane nothing else moves t: the shift is all of the difference.
    rgb, depth, label = frame
    plain = add_handle(copy_models(tmp_path / "plain"))
    shifted = add_handle(copy_models(tmp_path / "shifted"), centre_shift={"tableware": 0.02})
    a = Estimator(plain, upright_within=None).estimate(rgb, depth, K, label, CATEGORIES)
    b = Estimator(shifted, upright_within=None).estimate(rgb, depth, K, label, CATEGORIES)
    ea, eb = {e.object_id: e for e in a.instances}, {e.object_id: e for e in b.instances}
    np.testing.assert_array_equal(ea[3].R, eb[3].R)
    np.testing.assert_allclose(eb[3].t - ea[3].t, 0.02 * eb[3].R[:, 0], atol=1e-12)
    np.testing.assert_array_equal(ea[7].t, eb[7].t)


@pytest.mark.parametrize("edit, message", [
    (lambda h: h.update(categories=["bottle"]), "handle.categories"),
    (lambda h: h.update(categories=[]), "handle.categories"),
    (lambda h: h.update(window=18), "handle.window"),
    (lambda h: h.update(fill=1.5), "handle.fill"),
    (lambda h: h.update(length_scale=0.0), "handle.length_scale"),
    (lambda h: h.update(min_confidence=1.5), "handle.min_confidence"),
    (lambda h: h.update(supersample=0), "handle.supersample"),
    (lambda h: h.update(categories=["tableware", "tableware"]), "handle.categories"),
    (lambda h: h.update(centre_shift={"tableware": 0.5}), "handle.centre_shift"),
    (lambda h: h.update(centre_shift={"tableware": "1cm"}), "handle.centre_shift"),
    (lambda h: h.update(centre_shift={"container": 0.01}), "handle.centre_shift"),
    (lambda h: h.update(centre_shift=0.5), "handle.centre_shift"),
    (lambda h: h.update(categories=["tableware", "container"]), r"view \[-1, 4\]"),
    (lambda h: h["inputs"].update(view=[-1, 3]), "'handle' must take mask"),
    (lambda h: h.pop("fill"), "'handle.fill' is missing"),
])
def test_a_bad_handle_entry_is_named(with_handle, edit, message):
    edit_manifest(with_handle, lambda d: edit(d["handle"]))
    with pytest.raises(ModelError, match=message):
        load_manifest(with_handle)


def test_one_centre_shift_number_serves_every_category(tmp_path):
    folder = add_handle(copy_models(tmp_path / "two"), ("tableware", "container"), (PEAK_BIN, CONTAINER_PEAK),
                        centre_shift=0.01)
    assert load_manifest(folder).handle.centre_shift == (0.01, 0.01)
    edit_manifest(folder, lambda d: d["handle"].update(centre_shift={"container": -0.02}))
    assert load_manifest(folder).handle.centre_shift == (0.0, -0.02)


def test_a_two_fold_category_needs_an_even_number_of_bins(tmp_path):
    folder = add_handle(copy_models(tmp_path / "odd"), ("container",), (CONTAINER_PEAK,), bins=35)
    with pytest.raises(ModelError, match="handle.categories.*even number of bins"):
        load_manifest(folder)


def test_a_handle_graph_stamped_for_another_stage_is_refused(with_handle):
    constant_graph(with_handle / "handle.onnx", load_manifest(with_handle).facts(), stage="stage2")
    edit_manifest(with_handle, lambda d: d["handle"].update(sha256=sha256_file(with_handle / "handle.onnx")))
    with pytest.raises(ModelError, match="expected 'handle'") as info:
        ModelSet(with_handle)
    assert Path(info.value.path).name == "handle.onnx"


def test_a_handle_graph_of_another_view_size_is_refused(with_handle):
    constant_graph(with_handle / "handle.onnx", load_manifest(with_handle).facts(), size=16)
    edit_manifest(with_handle, lambda d: d["handle"].update(sha256=sha256_file(with_handle / "handle.onnx")))
    with pytest.raises(ModelError, match="shape"):
        ModelSet(with_handle)


def test_info_lists_the_handle_graph_and_where_each_x_comes_from(with_handle, capsys):
    from transnet_infer.cli.info import run_info

    assert run_info(with_handle, None) == 0
    text = capsys.readouterr().out
    assert "handle.onnx" in text and "ok" in text.split("handle.onnx")[1].splitlines()[0]
    assert "tableware" in text and "x from the silhouette" in text.split("tableware")[1].splitlines()[0]
    assert "x from the footprint" in text.split("container")[1].splitlines()[0]
    assert "handle handle.onnx in fp32" in text
