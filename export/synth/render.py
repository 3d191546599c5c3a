"""Mitsuba 3 (scalar_rgb) rendering of a SceneSpec, and exact ground truth by ray casting.

Colour: unidirectional path tracing with dielectric BSDFs (refraction, Fresnel reflection, total
internal reflection), an environment map and area or spot lights. With a ``background`` setting
only the object regions are rendered at full quality, through the film's crop window
(``crop_offset_x/y``, ``crop_width/height`` of ``hdrfilm``); the rest of the frame comes from a
cheap low-resolution render, upsampled, and the two are blended across a feathered border.
Ground truth: one ray per pixel
centre (docs/SPEC.md §1.1: integer (u, v) is a pixel centre), cast with ``Scene.ray_intersect`` from the
same K that is written to metadata, so depth, normals and labels are exact, not filtered.

Mitsuba's camera looks along local +z with +x to the left and +y up, and its film coordinate
of the centre of pixel u is u + 0.5; :func:`mitsuba_sensor` maps K onto that (tested).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.synth import textures
from export.synth.scene import SceneSpec, View
from transnet_infer.errors import InputError, MissingDependencyError
from transnet_infer.pipeline.camera import pixel_rays

_CV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0])  # OpenCV camera axes -> Mitsuba camera axes


def mitsuba():
    """Import mitsuba with the scalar_rgb variant (the llvm variants crash on these CPUs)."""
    try:
        import mitsuba as mi
    except ImportError as e:
        raise MissingDependencyError("mitsuba", "synth", "synthetic rendering") from e
    if mi.variant() != "scalar_rgb":
        mi.set_variant("scalar_rgb")
    return mi


def set_threads(n: int) -> None:
    """Threads of Mitsuba's renderer in this process."""
    mitsuba()
    import drjit as dr

    dr.set_thread_count(max(1, int(n)))


@dataclass(frozen=True)
class GroundTruth:
    """Per-pixel first-hit ground truth of one view; 0 / zero vectors where nothing was hit."""

    depth: np.ndarray  # (H, W) float32 z-depth (m) of the first surface, glass included
    normals: np.ndarray  # (H, W, 3) float32 unit camera-frame normals toward the camera
    label: np.ndarray  # (H, W) int32 object id / distractor label / 0
    depth_behind: np.ndarray  # (H, W) float32 z-depth of the first non-glass surface (straight ray)


def _transform(mi, M: np.ndarray):
    return mi.ScalarTransform4f(M.tolist())


def _pose_matrix(R: np.ndarray, t: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R @ np.diag(scale if scale is not None else np.ones(3))
    M[:3, 3] = t
    return M


def mitsuba_sensor(K: np.ndarray, width: int, height: int, view: View, spp: int, seed: int,
                   crop: tuple[int, int, int, int] | None = None):
    """A Mitsuba perspective sensor reproducing the pinhole K (fx = fy, no skew) at ``view``.

    ``crop`` = (x0, y0, x1, y1), exclusive ends: render only that window of the full film (the
    camera, hence every pixel's ray, stays that of the whole frame).
    """
    mi = mitsuba()
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    if abs(fx - fy) > 1e-6 * fx or abs(skew) > 1e-9:
        raise InputError("K", f"Mitsuba's pinhole needs fx == fy and no skew, got fx {fx}, fy {fy}, skew {skew}")
    to_world = np.eye(4)
    to_world[:3, :3] = view.R_wc @ _CV_TO_MITSUBA
    to_world[:3, 3] = view.C
    film = {"type": "hdrfilm", "width": int(width), "height": int(height),
            "rfilter": {"type": "gaussian"}, "pixel_format": "rgb"}
    if crop is not None:
        x0, y0, x1, y1 = (int(c) for c in crop)
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise InputError("crop", f"window {crop} is not inside the {width} x {height} film")
        film.update(crop_offset_x=x0, crop_offset_y=y0, crop_width=x1 - x0, crop_height=y1 - y0)
    return mi.load_dict({
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2 * np.arctan(width / (2 * fx)))),
        "principal_point_offset_x": float((width / 2 - (cx + 0.5)) / width),
        "principal_point_offset_y": float((height / 2 - (cy + 0.5)) / height),
        "near_clip": 0.01, "far_clip": 100.0,
        "to_world": _transform(mi, to_world),
        "sampler": {"type": "multijitter", "sample_count": int(spp), "seed": int(seed)},
        "film": film,
    })


def _bitmap_texture(mi, img_srgb: np.ndarray, repeats: tuple[float, float]) -> dict:
    return {"type": "bitmap", "bitmap": mi.Bitmap(textures.srgb_to_linear(img_srgb)), "raw": True,
            "to_uv": mi.ScalarTransform4f().scale([repeats[0], repeats[1], 1.0])}


def _rectangle(mi, centre, R, half, texture: dict) -> dict:
    return {"type": "rectangle", "to_world": _transform(mi, _pose_matrix(R, np.asarray(centre, float),
                                                                          np.array([half[0], half[1], 1.0]))),
            "bsdf": {"type": "diffuse", "reflectance": texture}}


def _table_bsdf(spec: SceneSpec, texture: dict) -> dict:
    """The table's finish: matte, glossy varnish (smooth plastic) or satin (rough plastic)."""
    if spec.table_material == "diffuse":
        return {"type": "diffuse", "reflectance": texture}
    bsdf = {"type": spec.table_material, "diffuse_reflectance": texture, "int_ior": 1.5}
    if spec.table_material == "roughplastic":
        bsdf.update(distribution="ggx", alpha=float(spec.table_roughness))
    return bsdf


def _room(mi, spec: SceneSpec) -> dict:
    """Table top, floor and four walls (no ceiling, so the sky lights the room)."""
    tx, ty = spec.table_half
    p_table, p_floor, p_wall = spec.texture_period
    L, zf = spec.room_half, spec.floor_z
    wall_h = spec.wall_top - zf
    table = _rectangle(mi, (0, 0, 0), np.eye(3), (tx, ty),
                       _bitmap_texture(mi, spec.table_texture, (2 * tx / p_table, 2 * ty / p_table)))
    table["bsdf"] = _table_bsdf(spec, table["bsdf"]["reflectance"])
    shapes = {
        "table": table,
        "floor": _rectangle(mi, (0, 0, zf), np.eye(3), (L, L),
                            _bitmap_texture(mi, spec.floor_texture, (2 * L / p_floor,) * 2)),
    }
    wall_tex = _bitmap_texture(mi, spec.wall_texture, (2 * L / p_wall, wall_h / p_wall))
    for k in range(4):
        a = k * np.pi / 2
        inward = -np.array([np.cos(a), np.sin(a), 0.0])
        side = np.array([-np.sin(a), np.cos(a), 0.0])
        R = np.stack([side, np.cross(inward, side), inward], 1)  # rectangle normal (+z) faces inward
        shapes[f"wall_{k}"] = _rectangle(mi, -inward * L + [0, 0, zf + wall_h / 2], R, (L, wall_h / 2), wall_tex)
    return shapes


def _glass_bsdf(glass) -> dict:
    bsdf = {"type": "dielectric" if glass.roughness == 0 else "roughdielectric",
            "int_ior": glass.ior, "ext_ior": 1.0,
            "specular_transmittance": {"type": "rgb", "value": list(glass.tint)}}
    if glass.roughness:
        bsdf.update(distribution="ggx", alpha=glass.roughness)
    return bsdf


@dataclass(frozen=True)
class SceneHandles:
    """The loaded Mitsuba scenes of one SceneSpec and the label of each shape id."""

    full: object  # mi.Scene with glass
    opaque: object  # mi.Scene without glass (what a depth sensor sees through it)
    labels: dict[str, int]
    glass_ids: frozenset[int]


def load_scene(spec: SceneSpec, mesh_paths: dict[int, Path], max_depth: int = 12) -> SceneHandles:
    """Build the Mitsuba scenes of ``spec``; ``mesh_paths`` maps object id -> its OBJ file.

    The OBJ files written to the dataset are the geometry rendered, so ground truth and the
    published meshes cannot disagree.
    """
    mi = mitsuba()
    opaque = _room(mi, spec)
    labels = {k: 0 for k in opaque}
    for d in spec.distractors:
        key = f"distractor_{d.label}"
        shape = {"type": d.kind, "to_world": _transform(mi, _pose_matrix(d.R, d.t, d.scale)),
                 "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": list(d.colour)}}}
        if d.kind == "sphere":
            shape["to_world"] = _transform(mi, _pose_matrix(d.R, d.t))
            shape["radius"] = float(d.scale[0])
        opaque[key] = shape
        labels[key] = d.label
    glass = {}
    for p in spec.objects:
        key = f"glass_{p.object_id}"
        glass[key] = {"type": "obj", "filename": os.fspath(mesh_paths[p.object_id]),
                      "to_world": _transform(mi, _pose_matrix(p.R, p.t)), "bsdf": _glass_bsdf(p.glass)}
        labels[key] = p.object_id
    env = {"type": "envmap", "bitmap": mi.Bitmap(spec.envmap), "scale": spec.env_scale,
           "to_world": mi.ScalarTransform4f().rotate([0, 0, 1], spec.env_azimuth).rotate([1, 0, 0], 90)}
    lights = {}
    for k, li in enumerate(spec.lights):
        if li.kind == "spot":
            # a point emitter, not a shape: nothing for labels or ground-truth rays to hit
            lights[f"light_{k}"] = {
                "type": "spot", "intensity": {"type": "rgb", "value": list(li.radiance)},
                "cutoff_angle": float(li.cutoff), "beam_width": float(0.75 * li.cutoff),
                # spots stand >= 0.3 m off the z axis (scene.py), so world z is never the view axis
                "to_world": mi.ScalarTransform4f().look_at(origin=li.centre.tolist(), target=list(li.target),
                                                           up=[0, 0, 1])}
            continue
        flip = np.diag([1.0, -1.0, -1.0])  # face down
        lights[f"light_{k}"] = {
            "type": "rectangle",
            "to_world": _transform(mi, _pose_matrix(flip, li.centre, np.array([*li.half_size, 1.0]))),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": list(li.radiance)}}}
        labels[f"light_{k}"] = 0
    integrator = {"type": "path", "max_depth": int(max_depth), "rr_depth": 8}
    # optimize=False: mesh merging would drop the shape ids that labels are read from
    full = mi.load_dict({"type": "scene", "integrator": integrator, "env": env, **lights, **opaque, **glass},
                        optimize=False)
    opaque_scene = mi.load_dict({"type": "scene", **opaque}, optimize=False)
    return SceneHandles(full, opaque_scene, labels, frozenset(p.object_id for p in spec.objects))


def render_hdr(handles: SceneHandles, K: np.ndarray, width: int, height: int, view: View, spp: int,
               seed: int, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Linear path-traced RGB (h, w, 3) float32 of the frame, or of its ``crop`` window only."""
    mi = mitsuba()
    sensor = mitsuba_sensor(K, width, height, view, spp, seed, crop)
    return np.array(mi.render(handles.full, sensor=sensor, spp=int(spp), seed=int(seed)), dtype=np.float32)


def object_regions(label: np.ndarray, ids: frozenset[int], scale: float = 1.5, pad: int = 12
                   ) -> list[tuple[int, int, int, int]]:
    """Windows (x0, y0, x1, y1), exclusive ends, that hold the network patches of every object of
    ``ids`` visible in ``label``.

    Stage 1's patch is a square of crop_scale (1.2) times the mask box's longer side L about the
    box centre; training jitter widens it to about 1.32 L and moves it by up to 0.06 L. Each
    object's window is the square of side ``scale`` L about that centre plus ``pad`` px on each
    side (the feathered seam). Two windows are merged into their bounding box when that box is no
    larger than the two windows together (one render then costs no more than two).
    """
    H, W = label.shape
    boxes = []
    for oid in sorted(ids):
        vs, us = np.nonzero(label == oid)
        if len(us) == 0:
            continue
        half = scale / 2 * max(us.max() - us.min() + 1, vs.max() - vs.min() + 1) + pad
        cu, cv = (us.min() + us.max() + 1) / 2, (vs.min() + vs.max() + 1) / 2
        boxes.append((max(0, int(np.floor(cu - half))), max(0, int(np.floor(cv - half))),
                      min(W, int(np.ceil(cu + half))), min(H, int(np.ceil(cv + half)))))

    def area(b):
        return max(0, b[2] - b[0]) * max(0, b[3] - b[1])

    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                union = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                if area(union) <= area(a) + area(b):
                    boxes[i] = union
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return boxes


def feather_weight(crop: tuple[int, int, int, int], width: int, height: int, pad: int) -> np.ndarray:
    """(h, w) blend weight of a window: 0 at its edges rising linearly to 1 at ``pad`` px inside,
    except along the frame's own edges, where there is nothing to blend with."""
    x0, y0, x1, y1 = crop

    def ramp(n: int, lo_open: bool, hi_open: bool) -> np.ndarray:
        i = np.arange(n, dtype=np.float32) + 0.5
        w = np.ones(n, np.float32)
        if lo_open:
            w = np.minimum(w, i / pad)
        if hi_open:
            w = np.minimum(w, (n - i) / pad)
        return w

    return np.outer(ramp(y1 - y0, y0 > 0, y1 < height), ramp(x1 - x0, x0 > 0, x1 < width))


def render_colour(handles: SceneHandles, K: np.ndarray, width: int, height: int, view: View, spp: int,
                  seed: int, exposure: float = 1.0, label: np.ndarray | None = None,
                  background: tuple[int, int] | None = None, pad: int = 12) -> np.ndarray:
    """Path-traced RGB (H, W, 3) uint8 sRGB, auto-exposed, isolated fireflies suppressed.

    Without ``background``: one full-frame render at ``spp``. With ``background`` = (scale, spp_bg)
    and the frame's ground-truth ``label``: the frame at width / scale x height / scale and spp_bg
    (its K rescaled about the image corner, so pixel centres line up after a bilinear upsample),
    then each object window of :func:`object_regions` at full resolution and ``spp``, blended in.
    When the windows cover most of the frame one full render is cheaper and is used instead.
    """
    if background is None or label is None:
        return tonemap(render_hdr(handles, K, width, height, view, spp, seed), exposure)
    import cv2

    scale, spp_bg = background
    regions = object_regions(label, handles.glass_ids, pad=pad)
    covered = np.zeros((height, width), bool)
    for x0, y0, x1, y1 in regions:
        covered[y0:y1, x0:x1] = True
    if covered.mean() > 0.75:
        return tonemap(render_hdr(handles, K, width, height, view, spp, seed), exposure)
    w_lo, h_lo = width // scale, height // scale
    K_lo = np.diag([1 / scale, 1 / scale, 1.0]) @ K
    K_lo[:2, 2] = (K[:2, 2] + 0.5) / scale - 0.5
    low = render_hdr(handles, K_lo, w_lo, h_lo, view, spp_bg, seed)
    img = cv2.resize(low, (width, height), interpolation=cv2.INTER_LINEAR)
    # windows may overlap: full-quality estimates are averaged by weight, and the background
    # only fills the weight that the windows leave below 1 (their feathered borders)
    acc = np.zeros_like(img)
    wsum = np.zeros((height, width, 1), np.float32)
    for k, crop in enumerate(regions):
        x0, y0, x1, y1 = crop
        # each window gets its own sample stream, so no two windows repeat one noise pattern
        patch = render_hdr(handles, K, width, height, view, spp, seed + 7919 * (k + 1), crop)
        w = feather_weight(crop, width, height, pad)[..., None]
        acc[y0:y1, x0:x1] += w * patch
        wsum[y0:y1, x0:x1] += w
    rest = np.clip(1 - wsum, 0, 1)
    img = (acc + rest * img) / np.maximum(wsum + rest, 1e-6)
    return tonemap(img, exposure)


def despeckle(img: np.ndarray, ratio: float = 4.0) -> np.ndarray:
    """Replace pixels far brighter than their 3x3 median (Monte Carlo fireflies) by that median."""
    import cv2

    med = cv2.medianBlur(img.astype(np.float32), 3)
    lum, lum_med = img.mean(-1), med.mean(-1)
    bad = lum > ratio * lum_med + 0.05
    out = img.copy()
    out[bad] = med[bad]
    return out


def tonemap(img: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear HDR -> uint8 sRGB: despeckle, scale the 97th luminance percentile to 0.9, Reinhard-ish
    shoulder above 0.8, sRGB encoding."""
    img = despeckle(np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0))
    lum = img.mean(-1)
    scale = exposure * 0.9 / max(float(np.percentile(lum, 97)), 1e-6)
    x = img * scale
    knee = 0.8
    x = np.where(x > knee, knee + (1 - knee) * np.tanh((x - knee) / (1 - knee)), x)
    return np.round(textures.linear_to_srgb(x) * 255).astype(np.uint8)


def trace_ground_truth(handles: SceneHandles, K: np.ndarray, width: int, height: int, view: View
                       ) -> GroundTruth:
    """Cast one ray per pixel centre through both scenes; first hit -> depth, normal, label."""
    mi = mitsuba()
    v, u = np.mgrid[:height, :width]
    rays_cam = pixel_rays(K, u, v).reshape(-1, 3)
    rays_world = rays_cam @ view.R_wc.T
    origin = mi.ScalarPoint3f(*view.C.tolist())
    n_pix = len(rays_cam)
    dist = np.zeros(n_pix)
    dist_behind = np.zeros(n_pix)
    normal = np.zeros((n_pix, 3))
    label = np.zeros(n_pix, np.int32)
    label_of = {}
    for i, d in enumerate(rays_world.tolist()):
        ray = mi.ScalarRay3f(origin, mi.ScalarVector3f(*d))
        si = handles.full.ray_intersect(ray)
        if not si.is_valid():
            continue
        dist[i] = si.t
        n = si.sh_frame.n
        normal[i] = (n[0], n[1], n[2])
        sid = si.shape.id()
        lab = label_of.get(sid)
        if lab is None:
            lab = label_of[sid] = handles.labels[sid]
        label[i] = lab
        if lab in handles.glass_ids:
            sb = handles.opaque.ray_intersect(ray)
            dist_behind[i] = sb.t if sb.is_valid() else 0.0
        else:
            dist_behind[i] = si.t
    n_cam = normal @ view.R_wc
    flip = np.einsum("ij,ij->i", n_cam, rays_cam) > 0
    n_cam[flip] *= -1
    n_cam[dist == 0] = 0
    z = rays_cam[:, 2]
    shape = (height, width)
    return GroundTruth((dist * z).reshape(shape).astype(np.float32),
                       n_cam.reshape(height, width, 3).astype(np.float32), label.reshape(shape),
                       (dist_behind * z).reshape(shape).astype(np.float32))
