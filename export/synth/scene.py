"""Object library, scene layout (objects on a textured table in a room) and camera views.

World frame: z up, the table top is the plane z = 0, the layout is centred on the origin.
Everything here is numpy only and follows from a ``numpy.random.Generator``; the renderer turns
a :class:`SceneSpec` into Mitsuba scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from export.synth import shapes, textures
from export.synth.profiles import LEGACY_VARIETY, Variety
from transnet_infer.categories import CATEGORIES
from transnet_infer.errors import InputError

SPLITS = ("train", "test")
_SPLIT_CODE = {"train": 1, "test": 2}
_LIBRARY_STREAM = 7  # rng stream of object shapes, apart from the scene streams


@dataclass(frozen=True)
class LibraryObject:
    """One object instance: its id in objects.csv, name, category, split and canonical mesh."""

    object_id: int
    name: str
    category: str
    split: str
    mesh: shapes.Mesh


@dataclass(frozen=True)
class Glass:
    """Dielectric material of one transparent object."""

    ior: float
    roughness: float  # GGX alpha; 0 = smooth dielectric
    tint: tuple[float, float, float]  # specular transmittance


@dataclass(frozen=True)
class Placed:
    """A library object on the table: model -> world rotation R and translation t (box centre)."""

    object_id: int
    R: np.ndarray
    t: np.ndarray
    glass: Glass


@dataclass(frozen=True)
class Distractor:
    """An opaque primitive ('cube' half-extents or 'sphere' radius in ``scale``); label = its id."""

    label: int
    kind: str
    R: np.ndarray
    t: np.ndarray
    scale: np.ndarray
    colour: tuple[float, float, float]


@dataclass(frozen=True)
class View:
    """A camera: R_wc (camera -> world rotation, OpenCV axes as columns) and centre C (world)."""

    R_wc: np.ndarray
    C: np.ndarray

    def world_to_camera(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model -> camera pose from a model -> world pose."""
        return self.R_wc.T @ R, self.R_wc.T @ (t - self.C)


@dataclass(frozen=True)
class Light:
    """An emitter: a rectangular area light facing down (centre, half sizes in m, RGB radiance),
    or a spot light at ``centre`` aimed at ``target`` (RGB intensity in ``radiance``, cone
    half-angle ``cutoff`` in degrees)."""

    centre: np.ndarray
    half_size: tuple[float, float]
    radiance: tuple[float, float, float]
    kind: str = "area"
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cutoff: float = 0.0


@dataclass(frozen=True)
class SceneSpec:
    """Everything needed to render one scene's frames."""

    objects: tuple[Placed, ...]
    distractors: tuple[Distractor, ...]
    views: tuple[View, ...]
    table_half: tuple[float, float]
    floor_z: float
    room_half: float
    wall_top: float  # wall height above the table (m); the sky lights the room over the walls
    table_texture: np.ndarray
    floor_texture: np.ndarray
    wall_texture: np.ndarray
    texture_period: tuple[float, float, float]  # metres per texture repeat: table, floor, wall
    envmap: np.ndarray  # linear RGB lat-long, y up (Mitsuba's convention)
    env_scale: float
    lights: tuple[Light, ...]
    env_azimuth: float = 0.0  # degrees, rotation of the environment about the world z axis
    table_material: str = "diffuse"  # diffuse | plastic | roughplastic (textured either way)
    table_roughness: float = 0.0  # GGX alpha of a roughplastic table


def _key(seed: int, universe: int) -> list[int]:
    """Entropy prefix of a stream family. Universe 0 is the original family; profiles use values
    >= 100, which no original key has in second place (7, 1 or 2), so families never collide."""
    if universe and universe < 100:
        raise InputError("universe", f"must be 0 or >= 100, got {universe}")
    return [seed, universe] if universe else [seed]


def scene_rng(seed: int, split: str, scene_index: int, *stream: int, universe: int = 0) -> np.random.Generator:
    """The generator of one scene (or of a sub-stream of it): independent of workers and order."""
    return np.random.default_rng([*_key(seed, universe), _SPLIT_CODE[split], scene_index, *stream])


def build_library(seed: int, n_train: int, n_test: int, universe: int = 0) -> tuple[LibraryObject, ...]:
    """Object instances of all six categories: per category n_train training then n_test test ones.

    Ids run from 1 in category order; names are ``<category>_<k>`` with k from 1 per category.
    Another ``universe`` draws other shapes (a dataset whose instances share none with this one).
    """
    if n_train < 1 or n_test < 1:
        raise InputError("instances", f"need at least one train and one test instance, got {n_train}, {n_test}")
    out, oid = [], 1
    for cat in CATEGORIES:
        for k in range(n_train + n_test):
            rng = np.random.default_rng([*_key(seed, universe), _LIBRARY_STREAM, cat.id, k])
            split = "train" if k < n_train else "test"
            out.append(LibraryObject(oid, f"{cat.name}_{k + 1}", cat.name, split,
                                     shapes.GENERATORS[cat.name](rng)))
            oid += 1
    return tuple(out)


def rotation_z(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation about a unit axis."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def footprint(points_xy: np.ndarray, margin: float) -> np.ndarray:
    """Convex hull (k, 2) float32 of points on the table, grown outward by about ``margin`` (m)."""
    hull = cv2.convexHull(points_xy.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    d = hull - hull.mean(0)
    hull = hull + margin * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return hull.astype(np.float32)


def footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two convex footprints intersect (cv2's exact convex-convex intersection)."""
    area, _ = cv2.intersectConvexConvex(a, b)
    return area > 0.0


def _sample_glass(rng: np.random.Generator, variety: Variety) -> Glass:
    ior = float(rng.choice([1.5, 1.5, 1.52, 1.49, 1.58]))
    rough = float(rng.uniform(*variety.glass_roughness)) if rng.random() < variety.glass_rough_p else 0.0
    tint = (1.0, 1.0, 1.0)
    if rng.random() < variety.glass_tint_p:
        tint = tuple(float(x) for x in 1.0 - rng.uniform(0.0, variety.glass_tint_max, 3))
    return Glass(ior, rough, tint)


def light_colour(rng: np.random.Generator, warmth: float) -> np.ndarray:
    """RGB multiplier of a light: warm (orange, warmth 1) to cool (bluish, -1), then a small
    random tint."""
    base = np.array([1.0 + 0.25 * warmth, 1.0, 1.0 - 0.35 * warmth])
    return base * (1 - 0.25 * rng.random(3))


def _sample_lights(rng: np.random.Generator, variety: Variety) -> tuple[Light, ...]:
    lights = []
    for _ in range(int(rng.integers(variety.lights[0], variety.lights[1] + 1))):
        power = rng.uniform(*variety.light_radiance)
        colour = tuple(float(c) for c in power * light_colour(rng, rng.uniform(*variety.light_warmth)))
        if variety.light_kind == "area":
            lights.append(Light(np.array([*rng.uniform(-0.8, 0.8, 2), rng.uniform(*variety.light_height)]),
                                (float(rng.uniform(0.4, 1.0)), float(rng.uniform(0.4, 1.0))), colour))
        else:
            a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.2)
            centre = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(*variety.light_height)])
            target = tuple(float(x) for x in (*rng.normal(0, 0.1, 2), 0.0))
            # intensity (W/sr) against area radiance: a spot 1-2 m away needs ~10x the value
            lights.append(Light(centre, (0.0, 0.0), tuple(10 * c for c in colour), "spot", target,
                                float(rng.uniform(25, 45))))
    return tuple(lights)


def _resting_rotation(rng: np.random.Generator, category: str) -> np.ndarray:
    """Mostly upright; sometimes tilted; bottles and cups sometimes lying on their side."""
    u = rng.random()
    spin = rotation_z(rng.uniform(0, 2 * np.pi))
    if u < 0.75:
        tilt = 0.0
    elif u < 0.88 or category not in ("bottle", "water_cup", "wine_cup"):
        tilt = rng.uniform(np.radians(4), np.radians(20))
    else:
        tilt = np.pi / 2
    axis = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0])
    return rotation_axis_angle(axis, tilt) @ spin


def _place(hulls: list[np.ndarray], local_xy: np.ndarray, radius: float,
           rng: np.random.Generator, tries: int = 60) -> np.ndarray | None:
    """A table position (x, y) whose footprint meets none of ``hulls``, or None."""
    for _ in range(tries):
        r, a = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        xy = np.array([r * np.cos(a), r * np.sin(a)])
        hull = footprint(local_xy + xy, 0.004)
        if not any(footprints_overlap(hull, h) for h in hulls):
            hulls.append(hull)
            return xy
    return None


def look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> View:
    """OpenCV camera at ``centre`` looking at ``target`` with world z up, rolled by ``roll`` (rad)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    return View(np.stack([c * x + s * y, -s * x + c * y, z], 1), np.asarray(centre, float))


def _envmap(rng: np.random.Generator, width: int = 256, sky: str = "windows") -> np.ndarray:
    """Lat-long environment (Mitsuba: y up, row 0 = zenith).

    ``windows``: a gradient sky plus a few broad bright windows. ``studio``: a grey room with
    a bright band (softboxes) around the horizon and one or two tall strip panels. Broad sources
    keep the caustics behind glass from turning into fireflies at low spp.
    """
    h = width // 2
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    up = np.cos(theta)[:, None, None]
    tone = textures.srgb_to_linear(textures.palette(rng, 2, saturation=0.3))
    if sky == "studio":
        img = (0.2 + 0.2 * tone[0]) * np.ones((h, width, 3))
        band = np.exp(-((theta - rng.uniform(0.35, 0.45) * np.pi) / rng.uniform(0.08, 0.2)) ** 2)
        img += rng.uniform(1.0, 2.5) * band[:, None, None] * (0.8 + 0.2 * tone[1])
        for _ in range(int(rng.integers(1, 3))):
            p0, half = rng.uniform(0, 2 * np.pi), rng.uniform(0.15, 0.35)
            strip = np.abs(np.angle(np.exp(1j * (phi - p0)))) < half
            img += rng.uniform(1.5, 3.5) * (strip[None, :] & (theta[:, None] < 0.6 * np.pi))[..., None]
        return img.astype(np.float32)
    img = np.where(up > 0, tone[0] * (0.4 + 0.6 * up), tone[1] * 0.15) * np.ones((h, width, 1))
    for _ in range(int(rng.integers(2, 6))):
        t0, p0 = rng.uniform(0.0, 0.9), rng.uniform(0, 2 * np.pi)
        size = rng.uniform(0.25, 0.6)
        d2 = ((theta[:, None] - t0) ** 2 + (np.angle(np.exp(1j * (phi[None] - p0))) * np.sin(t0)) ** 2)
        img += rng.uniform(1.0, 4.0) * np.exp(-d2 / size**2)[..., None] * (1 - 0.3 * rng.random(3))
    return img.astype(np.float32)


def sample_views(rng: np.random.Generator, n: int, targets: np.ndarray, keep_out: list[tuple[np.ndarray, float]],
                 distance: tuple[float, float], elevation: tuple[float, float] = (20.0, 70.0)
                 ) -> tuple[View, ...]:
    """n views at ``distance`` (m) from a point near the objects, ``elevation`` degrees above the table.

    Cameras closer than 5 cm to an object's bounding sphere (``keep_out``) are redrawn.
    """
    views = []
    while len(views) < n:
        target = targets[rng.integers(len(targets))] * rng.uniform(0.0, 0.6) + rng.normal(0, 0.02, 3)
        target[2] = rng.uniform(0.02, 0.08)
        d, elev, azim = rng.uniform(*distance), np.radians(rng.uniform(*elevation)), rng.uniform(0, 2 * np.pi)
        centre = target + d * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        if all(np.linalg.norm(centre - c) > r + 0.05 for c, r in keep_out):
            views.append(look_at(centre, target, np.radians(rng.normal(0, 4))))
    return tuple(views)


def sample_scene(rng: np.random.Generator, library: tuple[LibraryObject, ...], split: str, n_views: int,
                 variety: Variety = LEGACY_VARIETY, first_distractor_label: int | None = None) -> SceneSpec:
    """Lay out 3-8 objects of ``split`` (non-intersecting footprints), 0-2 distractors, views.

    Parameters
    ----------
    rng : numpy.random.Generator
        The scene's generator (see :func:`scene_rng`).
    library : tuple of LibraryObject
        All instances; only those of ``split`` are used.
    split : {'train', 'test'}
    n_views : int
        Camera views (frames) of the scene.
    variety : Variety
        Ranges of camera distance and elevation, glass, lights, environment, table and textures.
    first_distractor_label : int, optional
        Label of the first distractor; default one above the highest library id (docs/SPEC.md §3.6).
    """
    if split not in SPLITS:
        raise InputError("split", f"must be one of {SPLITS}, got {split!r}")
    pool = [o for o in library if o.split == split]
    n = min(int(rng.integers(3, 9)), len(pool))
    chosen = rng.choice(len(pool), n, replace=False)
    radius = rng.uniform(0.12, 0.25)
    hulls: list[np.ndarray] = []
    placed, keep_out = [], []
    for i in chosen:
        obj = pool[i]
        R = _resting_rotation(rng, obj.category)
        v = obj.mesh.vertices @ R.T
        xy = _place(hulls, v[:, :2], radius, rng)
        if xy is None:
            continue
        t = np.array([xy[0], xy[1], -v[:, 2].min()])
        placed.append(Placed(obj.object_id, R, t, _sample_glass(rng, variety)))
        keep_out.append((t, float(np.linalg.norm(obj.mesh.extents) / 2)))
    label = first_distractor_label or max(o.object_id for o in library) + 1
    distractors = []
    for k in range(int(rng.integers(0, 3))):
        kind = "cube" if rng.random() < 0.6 else "sphere"
        scale = rng.uniform(0.015, 0.05, 3) if kind == "cube" else np.full(3, rng.uniform(0.02, 0.045))
        R = rotation_z(rng.uniform(0, 2 * np.pi))
        corners = np.array([[sx, sy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) * scale
        xy = _place(hulls, (corners @ R.T)[:, :2], radius + 0.05, rng)
        if xy is None:
            continue
        colour = tuple(float(c) for c in textures.srgb_to_linear(textures.palette(rng, 1)[0]))
        distractors.append(Distractor(label + k, kind, R, np.array([xy[0], xy[1], scale[2]]), scale, colour))
        keep_out.append((distractors[-1].t, float(np.linalg.norm(scale))))
    if not placed:
        raise InputError("library", f"no {split} object could be placed")
    targets = np.array([p.t for p in placed])
    lights = _sample_lights(rng, variety)
    fam = variety.texture_families
    return SceneSpec(
        objects=tuple(placed), distractors=tuple(distractors),
        views=sample_views(rng, n_views, targets, keep_out, variety.distance, variety.elevation),
        table_half=(float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.4, 0.8))),
        floor_z=float(-rng.uniform(0.65, 0.8)), room_half=float(rng.uniform(1.3, 2.5)),
        wall_top=float(rng.uniform(0.8, 1.6)),
        table_texture=textures.make_texture(rng, families=fam), floor_texture=textures.make_texture(rng, families=fam),
        wall_texture=textures.make_texture(rng, families=fam),
        texture_period=(float(rng.uniform(0.2, 0.9)), float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.5, 2.0))),
        envmap=_envmap(rng, sky=variety.sky), env_scale=float(rng.uniform(*variety.env_scale)), lights=lights,
        env_azimuth=float(rng.uniform(0, 360)) if variety.env_rotation else 0.0,
        table_material=variety.table_materials[int(rng.integers(len(variety.table_materials)))],
        table_roughness=float(rng.uniform(*variety.table_roughness)))
