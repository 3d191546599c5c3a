"""The Estimator: validate -> crop -> stage 1 -> points -> stage 2 -> rotation -> results."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from . import inputs
from .errors import InputError, ModelError
from .models import Category, Manifest, ModelSet
from .pipeline import DEFAULT_UPRIGHT_WITHIN, crop, normalize, points, rotation, silhouette
from .pipeline import support as plane
from .results import FrameEstimate, InstanceEstimate, InstancePatches, SkippedInstance

# A predicted extent below this is clamped: a box must have a volume, and no object of the six
# categories is thinner than a millimetre.
MIN_SIZE_M = 1e-3
DEFAULT_CHUNK = 16


@dataclass(frozen=True)
class _Request:
    """One instance asked for, already cropped: key, category, detection score, box and patches.

    The full-size mask is dropped as soon as it is cropped, so a frame's memory grows by a few
    patches per instance, not by an image per instance (60 masks of an 8K frame are 2 GB); the
    categories whose x the handle graph reads keep the mask's bounding window (``outline``).
    """

    object_id: int
    category: Category
    score: float
    box: crop.CropBox
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    given_depth: np.ndarray | None = None
    given_normals: np.ndarray | None = None
    support: plane.Plane | None = None  # the plane it stands on, if one was found
    outline: tuple[np.ndarray, tuple[int, int]] | None = None  # the mask's window and its (u0, v0)


class Estimator:
    """Category-level 6D pose and size of transparent objects from one RGB-D frame.

    Parameters
    ----------
    models : path-like, optional
        A model folder (``manifest.json`` + the two graphs). Default: the models shipped with
        the package.
    providers : sequence of str, optional
        onnxruntime execution providers, in order of preference. Default: CPU only.
    threads : int, optional
        Intra-op threads per onnxruntime session. Default: onnxruntime's (one per core). The
        threads never spin-wait for work, so the Estimator shares the CPU well with the robot's
        other processes (docs/PERFORMANCE.md).
    num_points : int, optional
        Points sampled per instance. Default: the manifest's ``num_points``.
    seed : int
        Seed of the point sampling. Each call derives its generator from this seed and the
        instance's key, so equal inputs give equal answers in any order and from any thread.
    chunk_size : int
        At most this many instances go through a graph in one call; bounds memory for frames
        with many instances. onnxruntime's CPU arena grows with it (docs/RELIABILITY.md).
    precision : {"fp32", "bf16", "int8"}
        "bf16" (``backend="openvino"`` only) computes both graphs' learned layers in bf16 on the
        CPU's AMX or AVX-512 BF16 units (the arithmetic on the inputs ahead of them stays fp32).
        "int8" runs stage 1 through the folder's statically
        quantised ``stage1_int8`` graph (export/quantize.py, docs/PERFORMANCE.md); ModelError if
        the folder has none. A combination that cannot run is an InputError naming ``precision``.
    upright_within : float or None
        Degrees. An instance whose estimated z is within this angle of the normal of the plane
        it stands on (fitted to the raw depth around its mask: the table, which the sensor sees
        where it cannot see glass) takes that normal as its z; x is made orthogonal to it, and t
        moves along its ray toward where the box would stand on the plane, by the category's
        ``rest_weight`` of the way (the manifest's). Default 30; None or 0 turns it off (objects
        that are not upright on a surface, e.g. held in a hand). docs/SPEC.md §2.7.
    backend : {"onnxruntime", "openvino"}
        What runs the graphs. "openvino" needs the optional extra (``pip install
        'transnet-infer[openvino]'``; MissingDependencyError otherwise) and is imported only then.

    Notes
    -----
    Thread safety: one Estimator may be shared by any number of threads, without a lock.
    ``estimate`` keeps no state between calls and onnxruntime sessions are safe for concurrent
    ``run`` calls; concurrent calls give bit-for-bit the answers of sequential ones
    (tests/sdk/test_concurrency.py).
    """

    def __init__(
        self,
        models: Any = None,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
        num_points: int | None = None,
        seed: int = 0,
        chunk_size: int = DEFAULT_CHUNK,
        precision: str = "fp32",
        backend: str = "onnxruntime",
        upright_within: float | None = DEFAULT_UPRIGHT_WITHIN,
    ):
        num_points = inputs.check_int(num_points, "num_points", allow_none=True)
        upright_within = inputs.check_angle(upright_within, "upright_within")
        seed = inputs.check_int(seed, "seed", minimum=0)
        chunk_size = inputs.check_int(chunk_size, "chunk_size")
        self._models = ModelSet(models, providers=providers, threads=threads, precision=precision, backend=backend)
        if self.manifest.point_features != points.POINT_FEATURES:
            raise ModelError(
                self.model_dir,
                f"point_features {list(self.manifest.point_features)} differ from the features this runtime builds "
                f"{list(points.POINT_FEATURES)}",
            )
        self.num_points = num_points if num_points is not None else self.manifest.num_points
        self.seed = seed
        self.chunk_size = chunk_size
        self.upright_within = upright_within

    @property
    def manifest(self) -> Manifest:
        """The manifest of the loaded models."""
        return self._models.manifest

    @property
    def precision(self) -> str:
        """The precision asked for: "fp32", "bf16", or "int8"; what each stage computes in: ``stages``."""
        return self._models.precision

    @property
    def backend(self) -> str:
        """"onnxruntime" or "openvino": what runs the graphs."""
        return self._models.backend

    @property
    def device(self) -> str:
        """The device the graphs run on, as the backend names it."""
        return self._models.device

    @property
    def stages(self) -> dict[str, dict[str, str]]:
        """Per stage, the graph file and the precision it actually computes in (as the backend reports it)."""
        return {k: dict(v) for k, v in self._models.stages.items()}

    @property
    def providers(self) -> tuple[str, ...]:
        """The onnxruntime providers the sessions actually use."""
        return self._models.providers

    @property
    def model_dir(self):
        """The folder the models were loaded from."""
        return self._models.model_dir

    def estimate(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        masks: np.ndarray,
        categories: Mapping[int, str | int] | Sequence[str | int],
        *,
        depth_unit: float | None = None,
        scores: Mapping[int, float] | Sequence[float] | None = None,
        completed_depth: np.ndarray | None = None,
        normals: np.ndarray | None = None,
    ) -> FrameEstimate:
        """Estimate pose and size of every requested instance in one frame.

        Parameters
        ----------
        rgb : (H, W, 3) uint8 array
            Colour image, channels in R, G, B order.
        depth : (H, W) array
            Raw sensor depth. Floating point: metres (times ``depth_unit`` if given). Integer
            (e.g. uint16 PNG values): ``depth_unit`` metres per raw unit is required. 0, NaN,
            inf and negative values are invalid.
        K : (3, 3) array
            Camera intrinsics (docs/SPEC.md §1.2); a principal point more than one image size
            outside the image is refused.
        masks : array
            Either a label image (H, W) of integer instance ids, with ``categories`` a mapping
            ``{id: category}``; label values not in the mapping are ignored. Or a stack
            (n, H, W) of boolean masks (a single (H, W) boolean mask is a stack of one), with
            ``categories`` a sequence of n categories; instance keys are then 0..n-1.
        categories : mapping or sequence
            Category of each instance, by name (``"water_cup"``) or id (5).
        depth_unit : float, optional
            Metres per raw depth unit (0.001 for millimetre PNGs).
        scores : mapping or sequence, optional
            Detection scores of the masks, copied to the results (default 1.0).
        completed_depth : (H, W) float array, optional
            Depth in metres that replaces stage 1's completed depth (a better sensor, another
            completion network, or ground truth as in the paper's Table 6); 0, NaN, inf and
            negative values are invalid and sampled nowhere.
        normals : (H, W, 3) float array, optional
            Unit surface normals in the camera frame that replace stage 1's; pixels whose
            vector is not unit length within 10 % (e.g. the 0 of an unannotated pixel) are
            sampled nowhere. With both maps given, stage 1 does not run.

        Returns
        -------
        FrameEstimate
            The estimated instances in input order, the skipped ones with reasons, timings.

        Raises
        ------
        InputError
            Any argument that is unusable; the message names it.
        """
        t_start = time.perf_counter()
        rgb = inputs.check_rgb(rgb)
        shape = rgb.shape[:2]
        depth_m = inputs.check_depth(depth, shape, depth_unit)
        K = inputs.check_intrinsics(K, image_shape=shape)
        given_depth = None if completed_depth is None else inputs.check_completed_depth(completed_depth, shape)
        given_normals = None if normals is None else inputs.check_normals(normals, shape)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        support = None if self.upright_within is None else (K, self.seed)
        cropped = _cropper(self.manifest, rgb, depth_m, given_depth, given_normals, support)
        requests, skipped = self._requests(masks, categories, scores, shape, cropped)
        timings["crop"] = time.perf_counter() - t0

        estimates: list[InstanceEstimate] = []
        if requests:
            estimates, late_skips = self._run(requests, depth_m, K, timings)
            skipped.extend(late_skips)
        timings["total"] = time.perf_counter() - t_start
        order = {r.object_id: i for i, r in enumerate(requests)}
        estimates.sort(key=lambda e: order[e.object_id])
        return FrameEstimate(tuple(estimates), tuple(skipped), timings)

    def stage1(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        masks: np.ndarray,
        categories: Mapping[int, str | int] | Sequence[str | int],
        *,
        depth_unit: float | None = None,
    ) -> tuple[tuple[InstancePatches, ...], tuple[SkippedInstance, ...]]:
        """Stage 1 alone: each instance's patches with the completed depth and the normals.

        The arguments are those of :meth:`estimate` (no intrinsics: stage 1 does not use them).
        Use it to inspect or evaluate depth completion and normal estimation (Tables 4 and 5 of
        the paper: docs/RESULTS.md).

        Returns
        -------
        patches : tuple of InstancePatches
            In input order.
        skipped : tuple of SkippedInstance
            Instances with an empty mask.

        Raises
        ------
        InputError
            Any argument that is unusable; the message names it.
        """
        rgb = inputs.check_rgb(rgb)
        shape = rgb.shape[:2]
        depth_m = inputs.check_depth(depth, shape, depth_unit)
        requests, skipped = self._requests(masks, categories, None, shape, _cropper(self.manifest, rgb, depth_m))
        if not requests:
            return (), tuple(skipped)
        depth_c, normals = self._stage1(requests, depth_m, np.stack([r.rgb for r in requests]))
        patches = tuple(
            InstancePatches.make(r.object_id, r.category.name, r.box, r.mask, r.depth, depth_c[i], normals[i])
            for i, r in enumerate(requests)
        )
        return patches, tuple(skipped)

    def _run(self, requests: list[_Request], depth_m, K, timings):
        t0 = time.perf_counter()
        rgb_p = np.stack([r.rgb for r in requests])
        # Maps given by the caller are given for every request of the call, or for none.
        given_depth, given_normals = requests[0].given_depth is not None, requests[0].given_normals is not None
        if not (given_depth and given_normals):
            depth_c, normals = self._stage1(requests, depth_m, rgb_p)
        if given_depth:
            depth_c = np.stack([r.given_depth for r in requests])
        if given_normals:
            normals = np.stack([r.given_normals for r in requests])
        timings["stage1"] = time.perf_counter() - t0
        return self._stage2(requests, rgb_p, depth_c, normals, K, timings)

    def _stage1(self, requests: list[_Request], depth_m, rgb_p) -> tuple[np.ndarray, np.ndarray]:
        """Completed depth (n, P, P) metres and normals (n, P, P, 3) of the requests' patches.

        ``rgb_p`` holds their RGB patches, stacked (n, P, P, 3).
        """
        m = self.manifest
        dn = m.depth_norm
        depth_p = np.stack([r.depth for r in requests])
        fallback = None
        # The frame's median depth stands in for patches without a valid depth. Only computed when one
        # needs it: on an 8K frame it costs about a gigabyte of temporaries.
        if not normalize.valid_depth(depth_p, dn.range_min, dn.range_max).reshape(len(requests), -1).any(axis=1).all():
            fallback = normalize.median_valid_depth(depth_m, dn.range_min, dn.range_max)
            if fallback is None:
                raise InputError("depth", _out_of_range(depth_m, dn.range_min, dn.range_max))
        d_norm, lo, hi = normalize.normalize_depth(
            depth_p, dn.range_min, dn.range_max, dn.margin, dn.min_span, fallback=fallback
        )
        rgb_n = normalize.normalize_rgb(rgb_p, m.rgb_mean, m.rgb_std)
        feeds = {"rgb": rgb_n, "depth": d_norm[:, None]}
        out1 = self._models.run("stage1", feeds, self.chunk_size)
        depth_c = normalize.denormalize_depth(out1["depth_out"][:, 0], lo, hi)
        return depth_c, np.transpose(out1["normals"], (0, 2, 3, 1))

    def _stage2(self, requests: list[_Request], rgb_p, depth_c, normals, K, timings):
        t0 = time.perf_counter()
        samplable = _samplable(np.stack([r.mask for r in requests]), depth_c, normals,
                               unit_normals=requests[0].given_normals is not None)
        kept, indices, skipped = [], [], []
        for i, r in enumerate(requests):
            if not samplable[i].any():
                skipped.append(
                    SkippedInstance(r.object_id, r.category.name,
                                    "no pixel of the mask has a positive completed depth and a finite unit normal")
                )
                continue
            kept.append(i)
            indices.append(points.sample_indices(samplable[i], self.num_points, self.seed, r.object_id))
        keep = [requests[i] for i in kept]
        if keep:
            feats, xyz = points.point_clouds(rgb_p, depth_c, normals, kept, [r.box for r in keep], K,
                                             np.stack(indices))
            priors = points.translation_prior(xyz)
            xyz -= priors[:, None]
        timings["points"] = time.perf_counter() - t0
        if not keep:
            return [], skipped

        t0 = time.perf_counter()
        onehot = np.zeros((len(keep), len(self.manifest.categories)), dtype=np.float32)
        onehot[np.arange(len(keep)), [r.category.id - 1 for r in keep]] = 1.0
        out2 = self._models.run("stage2", {"points": feats, "xyz": xyz, "category": onehot}, self.chunk_size)
        timings["stage2"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        finite = np.all([np.isfinite(v.reshape(len(keep), -1)).all(axis=1) for v in out2.values()], axis=0)
        axial = np.array([r.category.symmetry == "axial" for r in keep])
        z_conf = out2["z_conf"][:, 0].astype(np.float64)
        x_conf = out2["x_conf"][:, 0].astype(np.float64)
        R = rotation.rotation_from_axes(
            np.where(finite[:, None], out2["z_axis"], [0.0, 0.0, 1.0]),
            np.where(finite[:, None], out2["x_axis"], [1.0, 0.0, 0.0]),
            # z_conf > 0 keeps z exact whenever c_x = 0, even if a sigmoid rounds to 0.
            np.where(finite & ~axial, z_conf, 1.0),
            np.where(axial | ~finite, 0.0, x_conf),
        )
        planes = [r.support if finite[i] else None for i, r in enumerate(keep)]
        R, upright = _upright(R, [None if p is None else p.normal for p in planes], self.upright_within)
        for i, r in enumerate(keep):
            if finite[i] and r.category.x_axis == "footprint":
                R[i] = _x_from_footprint(R[i], xyz[i])
        t_net = priors + out2["t_res"].astype(np.float64)
        read = np.zeros(len(keep), dtype=bool)
        if self.manifest.handle is not None:
            R, x_conf, read = self._x_from_silhouette(R, x_conf, keep, finite, t_net, K)
        estimates = []
        for i, r in enumerate(keep):
            if not finite[i]:
                skipped.append(SkippedInstance(r.object_id, r.category.name, "the network returned non-finite values"))
                continue
            t = t_net[i]
            if read[i]:
                # Stage 2 cannot tell the tableware's handle side, so its centre sits near the
                # body's axis; the box's centre is toward the handle (the category's shift).
                h = self.manifest.handle
                t = t + h.centre_shift[h.categories.index(r.category.name)] * R[i][:, 0]
            size = np.maximum(np.asarray(r.category.mean_size) + out2["s_res"][i], MIN_SIZE_M)
            if upright[i]:
                t, size = _rested(t, size, planes[i], r.category.rest_weight)
            estimates.append(
                InstanceEstimate.make(r.object_id, r.category.name, R[i], t, size, r.score, z_conf[i], x_conf[i])
            )
        timings["rotation"] = time.perf_counter() - t0
        return estimates, skipped

    def _x_from_silhouette(self, R: np.ndarray, x_conf: np.ndarray, keep: list[_Request], finite: np.ndarray,
                           t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, x_conf, read) with x read from the upright silhouette by the handle graph (z kept
        exactly) and its confidence the reading's, for the instances that kept an outline and whose
        reading is at least the manifest's ``min_confidence``; ``read`` marks them."""
        h = self.manifest.handle
        views, numbers, slots, frames, which = [], [], [], [], []
        for i, r in enumerate(keep):
            frame = silhouette.view_frame(t[i], R[i][:, 2]) if finite[i] and r.outline is not None else None
            got = None if frame is None else silhouette.upright_view(
                r.outline[0], K, r.outline[1], frame, h.size, h.fill, h.supersample)
            if got is None:
                continue
            views.append(got[0])
            numbers.append(silhouette.view_numbers(frame, got[1], t[i], h.length_scale))
            slots.append(h.categories.index(r.category.name))
            frames.append(frame)
            which.append(i)
        read = np.zeros(len(keep), dtype=bool)
        if not which:
            return R, x_conf, read
        logits = self._models.run("handle", {"mask": np.stack(views)[:, None],
                                             "view": silhouette.view_vector(numbers, slots, len(h.categories))},
                                  self.chunk_size)["azimuth_logits"]
        R, x_conf = R.copy(), x_conf.copy()
        for i, slot, frame, row in zip(which, slots, frames, logits, strict=True):
            phi, confidence = silhouette.read_azimuth(row, h.window, h.periods[slot])
            if confidence >= h.min_confidence:
                R[i] = rotation.rotation_from_axes(R[i][:, 2], silhouette.axis_at(phi, frame), 1.0, 0.0)
                x_conf[i] = confidence
                read[i] = True
        return R, x_conf, read

    def _category(self, key: Any, argument: str) -> Category:
        try:
            return self.manifest.category(inputs.check_category_key(key, argument))
        except KeyError:
            known = ", ".join(f"{c.id}={c.name}" for c in self.manifest.categories)
            raise InputError(argument, f"unknown category {key!r} (known: {known})") from None

    def _requests(self, masks, categories, scores, shape, cropped) -> tuple[list[_Request], list[SkippedInstance]]:
        """Validate masks, categories and scores; ``cropped(key, mask, category, score)`` makes each request."""
        requests, skipped = [], []
        for asked in inputs.check_masks(masks, categories, scores, shape):
            category = self._category(asked.category, f"categories[{asked.key}]")
            if asked.mask is None:
                skipped.append(SkippedInstance(asked.key, category.name, asked.empty))
            else:
                requests.append(cropped(asked.key, asked.mask, category, asked.score))
        return requests, skipped


def _cropper(m: Manifest, rgb: np.ndarray, depth_m: np.ndarray, given_depth: np.ndarray | None = None,
             given_normals: np.ndarray | None = None, support: tuple[np.ndarray, int] | None = None):
    """``cropped(key, mask, category, score)``: the request of one instance, its patches cut from the frame."""

    def cropped(object_id: int, mask: np.ndarray, category: Category, score: float) -> _Request:
        box = crop.box_from_mask(mask, m.crop_scale, m.min_crop_px, m.patch_size)
        outline = None
        if m.handle is not None and category.name in m.handle.categories:
            v0, v1, u0, u1 = crop.mask_bounds(mask)
            outline = (np.array(mask[v0:v1 + 1, u0:u1 + 1], dtype=bool), (u0, v0))
        return _Request(
            object_id, category, score, box, *crop.crop_instance(rgb, depth_m, mask, box),
            None if given_depth is None else crop.crop_patch(given_depth, box, cv2.INTER_NEAREST),
            None if given_normals is None else crop.crop_patch(given_normals, box, cv2.INTER_NEAREST),
            None if support is None else plane.support_plane(depth_m, support[0], mask, support[1], object_id),
            outline,
        )

    return cropped


def _upright(R: np.ndarray, normals: list[np.ndarray | None], within: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(R with z replaced by the support normal where one was found within ``within`` degrees of
    R's z (x made orthogonal to it), the others unchanged; the bool mask of those replaced)."""
    found = np.array([n is not None for n in normals])
    if within is None or not found.any():
        return R, np.zeros(len(R), dtype=bool)
    n = np.stack([v if v is not None else R[i][:, 2] for i, v in enumerate(normals)])
    z = R[:, :, 2]
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(z, n), axis=1), np.einsum("ij,ij->i", z, n)))
    snap = found & (angle <= within)
    if snap.any():
        R = R.copy()
        R[snap] = rotation.rotation_from_axes(n[snap], R[snap][:, :, 0], 1.0, 0.0)
    return R, snap


def _rested(t: np.ndarray, size: np.ndarray, support: plane.Plane, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, size) of an upright box on its support plane: t moved along its ray ``weight`` of the
    way to where the box's bottom would lie on the plane (the category's ``rest_weight``), the
    height then made to reach down to the plane; both unchanged where the weight is 0, the move
    is ill-posed or it is over ``MAX_SHIFT_M``."""
    rested = plane.rest_on(t, float(size[2]), support) if weight > 0 else None
    if rested is None or np.linalg.norm(rested - t) > plane.MAX_SHIFT_M:
        return t, size
    t = t + weight * (rested - t)
    size = size.copy()
    size[2] = max(2.0 * (support.normal @ t - support.offset), MIN_SIZE_M)
    return t, size


def _x_from_footprint(R: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """R with its x axis replaced by the points' footprint direction about R's z (z kept exactly).

    The footprint's sign is free; the one nearer the network's x is taken, so that the answer moves
    continuously with it. A footprint without a direction keeps R.
    """
    x = rotation.footprint_axis(xyz, R[:, 2])
    if x is None:
        return R
    return rotation.rotation_from_axes(R[:, 2], x if x @ R[:, 0] >= 0 else -x, 1.0, 0.0)


def _samplable(masks: np.ndarray, depth_c: np.ndarray, normals: np.ndarray, unit_normals: bool) -> np.ndarray:
    """(n, P, P) pixels stage 2 may sample: inside the mask, with a finite completed depth > 0 and a
    finite normal, of unit length within 10 % with ``unit_normals`` (maps given by the caller, where
    an unannotated pixel is 0)."""
    ok = masks & (depth_c > 0) & np.isfinite(depth_c) & np.isfinite(normals).all(axis=-1)
    if unit_normals:
        ok &= np.abs(np.linalg.norm(normals, axis=-1) - 1.0) < 0.1
    return ok


def _out_of_range(depth_m: np.ndarray, range_min: float, range_max: float) -> str:
    """Why no pixel of a frame is inside the models' depth range, with the depths that were found."""
    found = depth_m[depth_m > 0]
    lo, hi = float(found.min()), float(found.max())
    if lo > range_max:
        cause = ("all farther than the models see: likely the depth unit, e.g. millimetre values read with "
                 "depth_unit 1.0 instead of 0.001")
    elif hi < range_min:
        cause = "all nearer than the models see: likely the depth unit, e.g. a depth_unit 1000 times too small"
    else:
        cause = "none within it: check the depth unit (metres per raw unit) and the scene's distance"
    return (f"has no pixel inside the models' depth range [{range_min}, {range_max}] m: the valid depths "
            f"found span [{lo:g}, {hi:g}] m; {cause}")
