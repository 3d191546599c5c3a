"""Model folders: the manifest, hash and graph checks, and the one place that compiles the graphs.

``ModelSet`` reads each graph, checks its hash, and hands the same bytes to a backend
(``transnet_infer.backends``: onnxruntime, or OpenVINO when asked for); the interface and metadata
checks below apply to whatever backend compiled it.

A model folder holds ``manifest.json`` and the two graphs it names (docs/ARCHITECTURE.md). The
manifest is the single source of every constant that describes a model (patch size, point
count, normalisation, categories, mean sizes); nothing here or elsewhere in the runtime repeats
them.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import backends
from .backends import TensorInfo
from .categories import BY_ID, SYMMETRIES
from .errors import InputError, ModelError
from .inputs import is_integer, is_number
from .pipeline import silhouette

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1
METADATA_MANIFEST_KEY = "transnet_infer.manifest"
METADATA_STAGE_KEY = "transnet_infer.stage"
METADATA_PRECISION_KEY = "transnet_infer.precision"
STAGES = ("stage1", "stage2")
# Optional graph entries: a replacement for one stage, picked by ModelSet(precision=...).
INT8_ENTRY = "stage1_int8"
# Optional graph entry: the handle net, which reads the azimuth of x from the upright silhouette
# (``pipeline.silhouette``) for the categories it names; python -m export.silhouette adds it.
HANDLE_ENTRY = "handle"
GRAPH_ENTRIES = (*STAGES, INT8_ENTRY, HANDLE_ENTRY)
# Where a category's x axis comes from: stage 2's x decoder, or the longer side of the least
# rectangle holding the instance's points seen along the estimated z
# (``pipeline.rotation.footprint_axis``; docs/SPEC.md §2.6, §6).
X_AXIS_SOURCES = ("network", "footprint")


def x_axis_allowed(x_axis: object, symmetry: str) -> bool:
    """Whether a category of ``symmetry`` may take its x axis from ``x_axis`` (axial ones have none)."""
    return x_axis in X_AXIS_SOURCES and not (x_axis == "footprint" and symmetry == "axial")


# How far an upright instance's centre moves toward resting on its support plane when the
# manifest does not say (docs/SPEC.md §2.7, §6.2): half way, the average of the two estimates.
DEFAULT_REST_WEIGHT = 0.5


def rest_weight_allowed(value: object) -> bool:
    """Whether ``value`` is a rest weight: a real number (not a bool) in [0, 1]."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0


@dataclass(frozen=True)
class Category:
    """A category as the models know it: its row of docs/SPEC.md §2.1, the size prior of its meshes,
    where its x axis comes from (``X_AXIS_SOURCES``) and how far its centre moves toward its
    support plane (``rest_weight``, docs/SPEC.md §2.7); docs/SPEC.md §6."""

    id: int
    name: str
    symmetry: str
    mean_size: tuple[float, float, float]
    x_axis: str = "network"
    rest_weight: float = DEFAULT_REST_WEIGHT


@dataclass(frozen=True)
class DepthNorm:
    """Constants of the per-patch depth normalisation (docs/ARCHITECTURE.md)."""

    range_min: float
    range_max: float
    margin: float
    min_span: float


@dataclass(frozen=True)
class GraphSpec:
    """One graph of a model folder: its file, hash and the names and shapes of its tensors.

    A shape entry of -1 is a dynamic axis.
    """

    file: str
    sha256: str
    inputs: Mapping[str, tuple[int, ...]]
    outputs: Mapping[str, tuple[int, ...]]


@dataclass(frozen=True)
class HandleSpec:
    """The handle graph and how to feed and read it (the manifest's ``handle`` entry).

    ``graph`` takes ``mask`` (n, 1, size, size), the upright views of ``pipeline.silhouette``
    made with ``fill`` and ``supersample``, and ``view`` (n, 2 + C): the sine of the view's
    elevation, the view's half-side over ``length_scale`` metres, and the one-hot of the
    instance's category in ``categories`` (C = their number, 0 when there is one); it gives
    ``azimuth_logits`` (n, bins). The azimuth is read over ``window`` bins each side of the best
    (``periods``: 2 for a category whose x is known up to its sign, from its symmetry), and taken
    for the x axis of the instances of ``categories`` where the probability in that window is
    ``min_confidence`` or more; their centres then move ``centre_shift`` metres (one per
    category) along that x (docs/SPEC.md §2.8).
    """

    graph: GraphSpec
    categories: tuple[str, ...]
    size: int
    bins: int
    fill: float
    supersample: int
    length_scale: float
    window: int
    min_confidence: float
    periods: tuple[int, ...]
    centre_shift: tuple[float, ...]


@dataclass(frozen=True)
class Manifest:
    """The parsed, validated ``manifest.json`` of a model folder."""

    format_version: int
    patch_size: int
    num_points: int
    crop_scale: float
    min_crop_px: int
    rgb_mean: tuple[float, float, float]
    rgb_std: tuple[float, float, float]
    depth_norm: DepthNorm
    point_features: tuple[str, ...]
    categories: tuple[Category, ...]
    stage1: GraphSpec
    stage2: GraphSpec
    provenance: Mapping[str, Any]
    raw: Mapping[str, Any]
    stage1_int8: GraphSpec | None = None
    handle: HandleSpec | None = None

    def graph(self, entry: str) -> GraphSpec:
        """The graph of a manifest entry (``GRAPH_ENTRIES``)."""
        found = getattr(self, entry)
        return found.graph if isinstance(found, HandleSpec) else found

    def facts(self) -> dict[str, Any]:
        """The manifest without its file entries: what each graph's metadata_props must repeat."""
        return {k: v for k, v in self.raw.items() if k not in GRAPH_ENTRIES}

    def category(self, key: int | str) -> Category:
        """Look a category up by id or name (any case: ``Bottle``); KeyError if the models do not know it."""
        name = key.strip().lower() if isinstance(key, str) else None
        for c in self.categories:
            if key == c.id or name == c.name:
                return c
        raise KeyError(key)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: object) -> Manifest:
        """Validate a manifest dictionary; every problem is a ModelError naming ``source``."""
        if not isinstance(d, Mapping):
            raise ModelError(source, "manifest is not a JSON object")
        get = _Getter(d, source)
        version = get.int_("format_version")
        if version != FORMAT_VERSION:
            raise ModelError(source, f"format_version {version} is not supported (expected {FORMAT_VERSION})")
        patch = get.int_("patch_size", minimum=8)
        dn = get.mapping("depth_norm")
        dget = _Getter(dn, source, prefix="depth_norm.")
        depth_norm = DepthNorm(
            range_min=dget.float_("range_min", minimum=0.0),
            range_max=dget.float_("range_max", minimum=0.0),
            margin=dget.float_("margin", minimum=0.0),
            min_span=dget.float_("min_span", minimum=1e-6),
        )
        if depth_norm.range_max <= depth_norm.range_min:
            raise ModelError(source, "depth_norm.range_max must exceed depth_norm.range_min")
        categories = tuple(_parse_category(c, source, i) for i, c in enumerate(get.list_("categories")))
        if not categories:
            raise ModelError(source, "categories is empty")
        ids = [c.id for c in categories]
        if sorted(ids) != list(range(1, len(ids) + 1)):
            raise ModelError(source, f"category ids must be 1..{len(ids)}, got {ids}")
        features = tuple(get.list_("point_features"))
        if not all(isinstance(f, str) for f in features) or not features:
            raise ModelError(source, "point_features must be a non-empty list of names")
        stages = {s: _parse_graph(get.mapping(s), source, s) for s in STAGES}
        int8 = _parse_graph(get.mapping(INT8_ENTRY), source, INT8_ENTRY) if INT8_ENTRY in d else None
        # The int8 graph stands in for stage 1, so it must have stage 1's interface exactly.
        if int8 is not None and (int8.inputs, int8.outputs) != (stages["stage1"].inputs, stages["stage1"].outputs):
            raise ModelError(source, f"manifest field '{INT8_ENTRY}' must have the inputs and outputs of 'stage1'")
        handle = _parse_handle(get.mapping(HANDLE_ENTRY), source, categories) if HANDLE_ENTRY in d else None
        return cls(
            format_version=version,
            patch_size=patch,
            num_points=get.int_("num_points", minimum=1),
            crop_scale=get.float_("crop_scale", minimum=1.0),
            min_crop_px=get.int_("min_crop_px", minimum=1),
            rgb_mean=get.vector("rgb_mean", 3),
            rgb_std=get.vector("rgb_std", 3, positive=True),
            depth_norm=depth_norm,
            point_features=features,
            categories=tuple(sorted(categories, key=lambda c: c.id)),
            stage1=stages["stage1"],
            stage2=stages["stage2"],
            provenance=dict(get.mapping("provenance")),
            raw=json.loads(json.dumps(d)),
            stage1_int8=int8,
            handle=handle,
        )


class _Getter:
    """Typed access to manifest fields with errors that name the field."""

    def __init__(self, d: Mapping[str, Any], source: object, prefix: str = ""):
        self.d, self.source, self.prefix = d, source, prefix

    def _get(self, key: str) -> Any:
        if key not in self.d:
            raise ModelError(self.source, f"manifest field '{self.prefix}{key}' is missing")
        return self.d[key]

    def _bad(self, key: str, what: str) -> ModelError:
        return ModelError(self.source, f"manifest field '{self.prefix}{key}' must be {what}, got {self.d[key]!r}")

    def int_(self, key: str, minimum: int | None = None) -> int:
        v = self._get(key)
        if not is_integer(v) or (minimum is not None and v < minimum):
            raise self._bad(key, "an integer" + (f" >= {minimum}" if minimum is not None else ""))
        return v

    def float_(self, key: str, minimum: float | None = None) -> float:
        v = self._get(key)
        if not is_number(v) or not np.isfinite(v):
            raise self._bad(key, "a finite number")
        if minimum is not None and v < minimum:
            raise self._bad(key, f"a number >= {minimum}")
        return float(v)

    def vector(self, key: str, n: int, positive: bool = False) -> tuple[float, ...]:
        v = self._get(key)
        ok = (
            isinstance(v, list)
            and len(v) == n
            and all(is_number(x) and np.isfinite(x) for x in v)
        )
        if not ok or (positive and min(v) <= 0):
            raise self._bad(key, f"a list of {n} finite{' positive' if positive else ''} numbers")
        return tuple(float(x) for x in v)

    def list_(self, key: str) -> list:
        v = self._get(key)
        if not isinstance(v, list):
            raise self._bad(key, "a list")
        return v

    def mapping(self, key: str) -> Mapping[str, Any]:
        v = self._get(key)
        if not isinstance(v, Mapping):
            raise self._bad(key, "an object")
        return v


def _parse_category(c: Any, source: object, i: int) -> Category:
    if not isinstance(c, Mapping):
        raise ModelError(source, f"categories[{i}] must be an object")
    get = _Getter(c, source, prefix=f"categories[{i}].")
    cid = get.int_("id", minimum=1)
    name = get._get("name")
    symmetry = get._get("symmetry")
    if symmetry not in SYMMETRIES:
        raise get._bad("symmetry", f"one of {SYMMETRIES}")
    spec = BY_ID.get(cid)
    # The category table is a contract (docs/SPEC.md §2.1, §6.2): a model that renames or re-symmetrises a category is
    # trained for a different task and would be silently wrong here.
    if spec is None or spec.name != name or spec.symmetry != symmetry:
        raise ModelError(
            source, f"categories[{i}] = ({cid}, {name!r}, {symmetry!r}) disagrees with the SPEC category table"
        )
    x_axis = c.get("x_axis", "network")
    if not x_axis_allowed(x_axis, symmetry):
        raise get._bad("x_axis", f"one of {X_AXIS_SOURCES} ('footprint' only for a category with an x axis)")
    rest_weight = c.get("rest_weight", DEFAULT_REST_WEIGHT)
    if not rest_weight_allowed(rest_weight):
        raise get._bad("rest_weight", "a number in [0, 1]")
    return Category(cid, name, symmetry, get.vector("mean_size", 3, positive=True), x_axis, float(rest_weight))


def _parse_graph(g: Mapping[str, Any], source: object, stage: str) -> GraphSpec:
    get = _Getter(g, source, prefix=f"{stage}.")
    file = get._get("file")
    sha = get._get("sha256")
    if not isinstance(file, str) or not file:
        raise get._bad("file", "a file name")
    if not isinstance(sha, str) or len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha):
        raise get._bad("sha256", "64 lowercase hex digits")

    def shapes(key: str) -> dict[str, tuple[int, ...]]:
        m = get.mapping(key)
        out = {}
        for name, shape in m.items():
            if not isinstance(shape, list) or not all(isinstance(x, int) and x >= -1 for x in shape):
                raise ModelError(source, f"manifest field '{stage}.{key}.{name}' must be a list of ints (-1 = dynamic)")
            out[name] = tuple(shape)
        if not out:
            raise ModelError(source, f"manifest field '{stage}.{key}' is empty")
        return out

    return GraphSpec(file=file, sha256=sha, inputs=shapes("inputs"), outputs=shapes("outputs"))


def _parse_handle(h: Mapping[str, Any], source: object, categories: tuple[Category, ...]) -> HandleSpec:
    graph = _parse_graph(h, source, HANDLE_ENTRY)
    get = _Getter(h, source, prefix=f"{HANDLE_ENTRY}.")
    names = get.list_("categories")
    known = {c.name: c for c in categories}
    if (not names or len(set(map(str, names))) != len(names)
            or any(not isinstance(n, str) or n not in known or known[n].symmetry not in silhouette.PERIODS
                   for n in names)):
        raise get._bad("categories", "a non-empty list of distinct categories of the manifest whose symmetry is "
                                     f"one of {sorted(silhouette.PERIODS)}")
    one_hot = silhouette.one_hot_length(len(names))
    mask, view, logits = graph.inputs.get("mask"), graph.inputs.get("view"), graph.outputs.get("azimuth_logits")
    ok = (
        sorted(graph.inputs) == ["mask", "view"] and list(graph.outputs) == ["azimuth_logits"]
        and len(mask) == 4 and mask[1] == 1 and mask[2] == mask[3] and mask[2] >= 8
        and list(view[1:]) == [2 + one_hot] and len(logits) == 2 and logits[1] >= 4
    )
    if not ok:
        raise ModelError(source, f"manifest field '{HANDLE_ENTRY}' must take mask [-1, 1, S, S] and view "
                                 f"[-1, {2 + one_hot}] (2 + the one-hot of its {len(names)} categories) and give "
                                 "azimuth_logits [-1, bins]")
    periods = tuple(silhouette.PERIODS[known[n].symmetry] for n in names)
    bins = logits[1]
    if max(periods) == 2 and bins % 2:
        raise get._bad("categories", f"categories whose x has a sign only with an even number of bins, not {bins}")
    fill = get.float_("fill", minimum=0.0)
    if not 0.0 < fill <= 1.0:
        raise get._bad("fill", "a number in (0, 1]")
    length_scale = get.float_("length_scale", minimum=0.0)
    if length_scale <= 0:
        raise get._bad("length_scale", "a positive number")
    window = get.int_("window", minimum=0)
    read_bins = bins // max(periods)
    if 2 * window + 1 >= read_bins:
        raise get._bad("window", f"an integer with 2 x window + 1 below the {read_bins} bins read")
    min_confidence = get.float_("min_confidence", minimum=0.0)
    if min_confidence > 1.0:
        raise get._bad("min_confidence", "a number in [0, 1]")
    shifts = h.get("centre_shift", {})
    if is_number(shifts):  # one number for every category (the form of the first handle entries)
        shifts = dict.fromkeys(names, shifts)
    if (not isinstance(shifts, Mapping) or any(k not in names for k in shifts)
            or any(not is_number(v) or not abs(v) <= 0.1 for v in shifts.values())):
        raise get._bad("centre_shift", "metres in [-0.1, 0.1], or a mapping from categories of the entry to them")
    return HandleSpec(graph, tuple(names), mask[2], bins, fill, get.int_("supersample", minimum=1),
                      length_scale, window, min_confidence, periods,
                      tuple(float(shifts.get(n, 0.0)) for n in names))


def default_model_dir() -> Path:
    """The models shipped with the package (installed as ``transnet_infer.bundled_models``).

    Falls back to the repository's ``models/`` folder when running from a checkout that was
    not installed.
    """
    import importlib.util

    spec = importlib.util.find_spec("transnet_infer.bundled_models")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            if (Path(loc) / MANIFEST_NAME).is_file():
                return Path(loc)
    checkout = Path(__file__).resolve().parent.parent / "models"
    if (checkout / MANIFEST_NAME).is_file():
        return checkout
    raise ModelError(checkout, "no bundled models found (the package was installed without its models/ folder)")


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of a byte string."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's contents."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def resolve_inside(model_dir: Path, name: str) -> Path:
    """Path of ``name`` inside ``model_dir``, refusing anything that resolves outside it.

    Absolute names, ``..`` components and symlinks that leave the folder are all refused: a
    manifest must never make the runtime open a file elsewhere.
    """
    if os.path.isabs(name) or Path(name).drive:
        raise ModelError(
            model_dir / MANIFEST_NAME, f"file {name!r} is an absolute path; it must lie in the model folder"
        )
    root = model_dir.resolve()
    path = (model_dir / name).resolve()
    if path.parent != root:
        raise ModelError(model_dir / name, "resolves outside the model folder; refused")
    return path


def load_manifest(model_dir: str | os.PathLike) -> Manifest:
    """Read and validate ``manifest.json`` of a model folder."""
    model_dir = Path(model_dir)
    path = model_dir / MANIFEST_NAME
    if not model_dir.is_dir():
        raise ModelError(model_dir, "model folder does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ModelError(path, f"cannot read manifest: {e.strerror or e}") from e
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelError(path, f"manifest is not valid JSON ({e})") from e
    return Manifest.from_dict(d, path)


def _check_tensors(
    path: Path, kind: str, actual: Sequence[TensorInfo], expected: Mapping[str, tuple[int, ...]]
) -> None:
    names = [a.name for a in actual]
    if sorted(names) != sorted(expected):
        raise ModelError(path, f"graph {kind} {sorted(names)} do not match the manifest's {sorted(expected)}")
    for a in actual:
        want = expected[a.name]
        if len(a.shape) != len(want) or any(w != -1 and w != g for w, g in zip(want, a.shape, strict=True)):
            raise ModelError(
                path, f"graph {kind[:-1]} '{a.name}' has shape {list(a.shape)}, the manifest says {list(want)}"
            )
        if a.dtype != "float32":
            raise ModelError(path, f"graph {kind[:-1]} '{a.name}' is {a.dtype}, expected float32")


def _check_metadata(path: Path, meta: Mapping[str, str], entry: str, manifest: Manifest) -> None:
    if meta.get(METADATA_STAGE_KEY) != entry:
        found = meta.get(METADATA_STAGE_KEY)
        raise ModelError(path, f"metadata '{METADATA_STAGE_KEY}' is {found!r}, expected {entry!r}")
    if entry == INT8_ENTRY and meta.get(METADATA_PRECISION_KEY) != "int8":
        found = meta.get(METADATA_PRECISION_KEY)
        raise ModelError(path, f"metadata '{METADATA_PRECISION_KEY}' is {found!r}, expected 'int8'")
    try:
        facts = json.loads(meta.get(METADATA_MANIFEST_KEY, ""))
    except json.JSONDecodeError as e:
        raise ModelError(path, f"metadata '{METADATA_MANIFEST_KEY}' is missing or not JSON") from e
    if facts != manifest.facts():
        diff = sorted(k for k in set(facts) | set(manifest.facts()) if facts.get(k) != manifest.facts().get(k))
        raise ModelError(path, f"metadata disagrees with the manifest on {diff}")


class ModelSet:
    """The two compiled graphs of a model folder, checked against its manifest.

    ``backend`` runs them (``"onnxruntime"``, the default, or ``"openvino"``, the optional extra);
    ``precision`` picks what they compute in: ``"fp32"``; ``"bf16"`` (OpenVINO only: both graphs'
    learned layers in bf16 on AMX / AVX-512 BF16, the arithmetic on the inputs ahead of them in
    fp32); ``"int8"`` (stage 1 from the folder's optional ``stage1_int8`` QDQ graph,
    export/quantize.py; stage 2 in the backend's fastest float precision, see ``backends.plan``).
    Graphs are compiled once and are safe to call from several threads at once; this object holds
    no other mutable state.
    """

    def __init__(
        self,
        model_dir: str | os.PathLike | None = None,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
        precision: str = "fp32",
        backend: str = backends.DEFAULT_BACKEND,
    ):
        self.model_dir = Path(model_dir) if model_dir is not None else default_model_dir()
        backend, precision = backends.check_choice(backend, precision)
        if backend != "onnxruntime" and providers:
            raise InputError("providers", f"are onnxruntime's; backend={backend!r} takes none, got {list(providers)}")
        if threads is not None and (not is_integer(threads) or threads < 1):
            raise ModelError(self.model_dir, f"threads must be a positive integer, got {threads!r}")
        bf16_capable = False
        if backend == "openvino":
            from .backends import openvino  # MissingDependencyError naming the extra when it is absent

            bf16_capable = openvino.bf16_capable()
        stage_plans = backends.plan(backend, precision, bf16_capable)
        self.manifest = load_manifest(self.model_dir)
        if precision == "int8" and self.manifest.stage1_int8 is None:
            raise ModelError(
                self.model_dir / MANIFEST_NAME,
                f"precision 'int8' needs a '{INT8_ENTRY}' graph entry, and this manifest has none "
                "(python -m export.quantize adds one)",
            )
        if self.manifest.handle is not None:
            stage_plans[HANDLE_ENTRY] = backends.StagePlan(HANDLE_ENTRY, stage_plans["stage2"].compute)
        self.backend, self.precision = backend, precision
        self._graphs: dict[str, backends.CompiledGraph] = {}
        for stage, sp in stage_plans.items():
            spec = self.manifest.graph(sp.entry)
            path = resolve_inside(self.model_dir, spec.file)
            try:
                data = path.read_bytes()
            except OSError as e:
                raise ModelError(path, f"cannot read graph: {e.strerror or e}") from e
            # Hash the very bytes handed to the backend, so nothing can change between check and load.
            digest = sha256_bytes(data)
            if digest != spec.sha256:
                raise ModelError(path, f"sha256 {digest} does not match the manifest's {spec.sha256}")
            graph = backends.compile_graph(backend, data, path, sp.compute, threads, providers)
            _check_tensors(path, "inputs", graph.inputs, spec.inputs)
            _check_tensors(path, "outputs", graph.outputs, spec.outputs)
            _check_metadata(path, graph.metadata, sp.entry, self.manifest)
            self._graphs[stage] = graph
        s1 = self._graphs["stage1"]
        self.providers = tuple(getattr(s1, "providers", ()))
        self.device = s1.device
        self.stages = {
            stage: {"graph": self.manifest.graph(sp.entry).file,
                    "precision": "int8" if sp.entry == INT8_ENTRY else self._graphs[stage].precision}
            for stage, sp in stage_plans.items()
        }

    def run(self, stage: str, feeds: Mapping[str, np.ndarray], chunk: int) -> dict[str, np.ndarray]:
        """Run one stage on a batch, in chunks of at most ``chunk`` instances along axis 0."""
        return self._graphs[stage].run(feeds, chunk)
