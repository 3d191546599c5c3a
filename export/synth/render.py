"""Mitsuba 3 (scalar_rgb) rendering of a SceneSpec, and exact ground truth by ray casting.

Colour: unidirectional path tracing with dielectric BSDFs (refraction, Fresnel reflection, total
internal reflection), an environment map and area lights. Ground truth: one ray per pixel
centre (SPEC 1: integer (u, v) is a pixel centre), cast with ``Scene.ray_intersect`` from the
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
from transnet_infer.camera import pixel_rays
from transnet_infer.errors import InputError, MissingDependencyError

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


def mitsuba_sensor(K: np.ndarray, width: int, height: int, view: View, spp: int, seed: int):
    """A Mitsuba perspective sensor reproducing the pinhole K (fx = fy, no skew) at ``view``."""
    mi = mitsuba()
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    if abs(fx - fy) > 1e-6 * fx or abs(skew) > 1e-9:
        raise InputError("K", f"Mitsuba's pinhole needs fx == fy and no skew, got fx {fx}, fy {fy}, skew {skew}")
    to_world = np.eye(4)
    to_world[:3, :3] = view.R_wc @ _CV_TO_MITSUBA
    to_world[:3, 3] = view.C
    return mi.load_dict({
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2 * np.arctan(width / (2 * fx)))),
        "principal_point_offset_x": float((width / 2 - (cx + 0.5)) / width),
        "principal_point_offset_y": float((height / 2 - (cy + 0.5)) / height),
        "near_clip": 0.01, "far_clip": 100.0,
        "to_world": _transform(mi, to_world),
        "sampler": {"type": "multijitter", "sample_count": int(spp), "seed": int(seed)},
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                 "rfilter": {"type": "gaussian"}, "pixel_format": "rgb"},
    })


def _bitmap_texture(mi, img_srgb: np.ndarray, repeats: tuple[float, float]) -> dict:
    return {"type": "bitmap", "bitmap": mi.Bitmap(textures.srgb_to_linear(img_srgb)), "raw": True,
            "to_uv": mi.ScalarTransform4f().scale([repeats[0], repeats[1], 1.0])}


def _rectangle(mi, centre, R, half, texture: dict) -> dict:
    return {"type": "rectangle", "to_world": _transform(mi, _pose_matrix(R, np.asarray(centre, float),
                                                                          np.array([half[0], half[1], 1.0]))),
            "bsdf": {"type": "diffuse", "reflectance": texture}}


def _room(mi, spec: SceneSpec) -> dict:
    """Table top, floor and four walls (no ceiling, so the sky lights the room)."""
    tx, ty = spec.table_half
    p_table, p_floor, p_wall = spec.texture_period
    L, zf = spec.room_half, spec.floor_z
    wall_h = spec.wall_top - zf
    shapes = {
        "table": _rectangle(mi, (0, 0, 0), np.eye(3), (tx, ty),
                            _bitmap_texture(mi, spec.table_texture, (2 * tx / p_table, 2 * ty / p_table))),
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
           "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90)}
    lights = {}
    for k, li in enumerate(spec.lights):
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


def render_colour(handles: SceneHandles, K: np.ndarray, width: int, height: int, view: View, spp: int,
                  seed: int, exposure: float = 1.0) -> np.ndarray:
    """Path-traced RGB (H, W, 3) uint8 sRGB, auto-exposed, isolated fireflies suppressed."""
    mi = mitsuba()
    sensor = mitsuba_sensor(K, width, height, view, spp, seed)
    img = np.array(mi.render(handles.full, sensor=sensor, spp=int(spp), seed=int(seed)), dtype=np.float32)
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
