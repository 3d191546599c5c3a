"""Procedural watertight meshes of the six categories, with real wall thickness.

Every object is a closed solid (outer surface, rim, inner surface, floor) so that a dielectric
BSDF has a well-defined inside. Axial objects are lofts of a 2D profile (r, z) traced from the
axis at the bottom, up the outside, over a rounded rim and down the inside back to the axis;
containers loft the same kind of profile over superellipse rings; tableware adds a swept-tube
handle (and, for jugs, a pulled-out spout). Meshes come out in the canonical frame of docs/SPEC.md §1.4:
box-centred, z up, x toward the handle / along the longer side, metres.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from transnet_infer.errors import InputError

SEGMENTS = 48  # ring resolution of axial lofts; chord error of a 5 cm radius is ~0.1 mm
CONTAINER_RATIO = (0.5, 0.8)  # range of a container's short / long side


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: vertices (V, 3) float64 metres, faces (F, 3) int64, outward winding."""

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def extents(self) -> np.ndarray:
        """Full extents (sx, sy, sz) of the axis-aligned box."""
        return self.vertices.max(0) - self.vertices.min(0)


def signed_volume(mesh: Mesh) -> float:
    """Volume enclosed by a closed mesh; positive when faces wind outward (divergence theorem)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def is_watertight(mesh: Mesh) -> bool:
    """True when every directed edge appears once and its reverse appears once (closed, oriented)."""
    f = mesh.faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    keys = directed[:, 0] * (len(mesh.vertices) + 1) + directed[:, 1]
    rev = directed[:, 1] * (len(mesh.vertices) + 1) + directed[:, 0]
    uniq, counts = np.unique(keys, return_counts=True)
    return bool(np.all(counts == 1) and np.isin(rev, uniq).all())


def merge(meshes: Sequence[Mesh]) -> Mesh:
    """Concatenate meshes into one (components stay separate solids)."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
    )


def box_centred(mesh: Mesh) -> Mesh:
    """Translate a mesh so that its axis-aligned box is centred on the origin (docs/SPEC.md §1.4)."""
    centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2.0
    return Mesh(mesh.vertices - centre, mesh.faces)


def loft(stations: Sequence[np.ndarray]) -> Mesh:
    """Closed mesh through a sequence of stations: a pole (3,) at each end, rings (n, 3) between.

    Consecutive rings are joined by quads (two triangles), the poles by fans. Rings must share
    n and a consistent point order. The winding is fixed afterwards by the sign of the volume.

    Parameters
    ----------
    stations : sequence of ndarray
        First and last are single points (shape (3,)); the others are rings (n, 3), n >= 3.

    Returns
    -------
    Mesh
        A watertight mesh with outward-facing triangles.
    """
    if len(stations) < 3 or np.ndim(stations[0]) != 1 or np.ndim(stations[-1]) != 1:
        raise InputError("stations", "need a pole at each end and at least one ring between")
    rings = [np.asarray(s, float) for s in stations[1:-1]]
    n = len(rings[0])
    if n < 3 or any(r.shape != (n, 3) for r in rings):
        raise InputError("stations", f"every ring must be ({n}, 3) with n >= 3")
    verts = np.concatenate([np.asarray(stations[0], float)[None], *rings,
                            np.asarray(stations[-1], float)[None]])
    k = np.arange(n)
    k1 = (k + 1) % n
    faces = [np.stack([np.zeros(n, int), 1 + k1, 1 + k], 1)]
    for i in range(len(rings) - 1):
        a, b = 1 + i * n, 1 + (i + 1) * n
        faces.append(np.stack([a + k, a + k1, b + k1], 1))
        faces.append(np.stack([a + k, b + k1, b + k], 1))
    last, top = 1 + (len(rings) - 1) * n, len(verts) - 1
    faces.append(np.stack([np.full(n, top), last + k, last + k1], 1))
    mesh = Mesh(verts, np.concatenate(faces).astype(np.int64))
    if signed_volume(mesh) < 0:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
    return mesh


def chaikin(points: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Corner-cutting subdivision of an open polyline (endpoints kept): rounds every corner.

    Parameters
    ----------
    points : ndarray (m, 2)
    iterations : int

    Returns
    -------
    ndarray (m', 2)
        The smoothed polyline; straight runs stay straight, corners become arcs.
    """
    p = np.asarray(points, float)
    for _ in range(iterations):
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        p = np.concatenate([p[:1], np.stack([q, r], 1).reshape(-1, 2), p[-1:]])
    return p


def simplify(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker simplification of an open polyline: drop points within ``tolerance`` (m)
    of the chord of their span, keeping both ends (fewer triangles on straight runs)."""
    p = np.asarray(points, float)
    keep = np.zeros(len(p), bool)
    keep[[0, -1]] = True
    spans = [(0, len(p) - 1)]
    while spans:
        i, j = spans.pop()
        if j <= i + 1:
            continue
        chord = p[j] - p[i]
        rel = p[i + 1:j] - p[i]
        dist = np.abs(chord[0] * rel[:, 1] - chord[1] * rel[:, 0]) / max(np.linalg.norm(chord), 1e-12)
        k = int(np.argmax(dist))
        if dist[k] > tolerance:
            keep[i + 1 + k] = True
            spans += [(i, i + 1 + k), (i + 1 + k, j)]
    return p[keep]


def offset_inward(profile: np.ndarray, distance: float) -> np.ndarray:
    """Offset an (r, z) polyline traced upward by ``distance`` toward the object's inside.

    The inside of a profile walked from bottom to top is on its left when r points right and
    z up, i.e. along the tangent rotated by +90 degrees. Points whose offset segment runs
    backward (the loops a concave bend tighter than ``distance`` would make) are dropped.
    """
    p = np.asarray(profile, float)
    tangent = np.gradient(p, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    q = p + distance * normal
    keep = [0]
    for i in range(1, len(q)):
        if np.dot(q[i] - q[keep[-1]], tangent[i]) > 1e-9:
            keep.append(i)
    return q[keep]


def vessel_profile(outer: np.ndarray, wall: float, floor_z: float, rim_points: int = 7) -> np.ndarray:
    """Closed (r, z) profile of an open vessel: outside up, rounded rim, inside down to the floor.

    Parameters
    ----------
    outer : ndarray (m, 2)
        Outer surface from the axis at the bottom (r = 0) to the rim, z non-decreasing at the end.
    wall : float
        Wall thickness (m).
    floor_z : float
        Height of the inner floor on the axis (m); the inside is clipped below it.
    rim_points : int
        Points of the half-round rim between the outer and the inner top.

    Returns
    -------
    ndarray (k, 2)
        From (0, 0) to (0, floor_z); the first and last points lie on the axis.
    """
    inner = offset_inward(outer, wall)
    inner = inner[inner[:, 0] > 1e-4]
    above = np.flatnonzero(inner[:, 1] > floor_z)
    if len(above) < 2 or above[0] == 0:
        raise InputError("floor_z", f"{floor_z:.4f} m leaves no inner wall above the floor")
    i = above[0]
    a, b = inner[i - 1], inner[i]
    s = (floor_z - a[1]) / (b[1] - a[1])
    inner = np.concatenate([[a + s * (b - a)], inner[i:]])
    top_out, top_in = outer[-1], inner[-1]
    centre, radius = (top_out + top_in) / 2.0, np.linalg.norm(top_out - top_in) / 2.0
    start = np.arctan2(*(top_out - centre)[::-1])
    phi = start + np.linspace(0.0, np.pi, rim_points + 2)[1:-1]
    rim = centre + radius * np.stack([np.cos(phi), np.sin(phi)], 1)
    return np.concatenate([outer, rim, inner[::-1], [[0.0, floor_z]]])


def superellipse_ring(a: float, b: float, exponent: float, n: int) -> np.ndarray:
    """n points (x, y) of |x/a|^p + |y/b|^p = 1 at equally spaced polar angles (p = 2: ellipse)."""
    theta = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = np.cos(theta), np.sin(theta)
    r = (np.abs(c / a) ** exponent + np.abs(s / b) ** exponent) ** (-1.0 / exponent)
    return np.stack([r * c, r * s], 1)


def revolve(profile: np.ndarray, ring: Callable[[float], np.ndarray] | None = None) -> Mesh:
    """Loft a closed (r, z) profile whose ends lie on the axis.

    ``ring(r)`` gives the (n, 2) horizontal ring of "radius" r (default: a circle of SEGMENTS
    points); containers pass superellipse rings offset by r.
    """
    ring = ring or (lambda r: superellipse_ring(r, r, 2.0, SEGMENTS))
    stations: list[np.ndarray] = [np.array([0.0, 0.0, profile[0, 1]])]
    for r, z in profile[1:-1]:
        xy = ring(float(r))
        stations.append(np.column_stack([xy, np.full(len(xy), z)]))
    stations.append(np.array([0.0, 0.0, profile[-1, 1]]))
    return loft(stations)


def _smooth_outer(control: list[tuple[float, float]]) -> np.ndarray:
    return simplify(chaikin(np.array(control, float), iterations=4), 5e-5)


def bottle(rng: np.random.Generator) -> Mesh:
    """Bottle: body, shoulder (round, conical or stepped), neck, thick base; axial."""
    R = rng.uniform(0.024, 0.045)
    H = rng.uniform(0.14, 0.30)
    rn = rng.uniform(0.009, min(0.017, 0.55 * R))
    neck = rng.uniform(0.02, 0.07) * H / 0.22
    shoulder = rng.uniform(0.45, 0.75) * (H - neck)
    waist = R * rng.uniform(0.85, 1.05)
    kind = rng.integers(3)
    control = [(0.0, 0.0), (R * 0.9, 0.0), (R, 0.004), (waist, 0.5 * shoulder), (R, shoulder)]
    if kind == 0:  # round shoulder
        control += [(0.8 * R, shoulder + 0.35 * (H - neck - shoulder)), (rn * 1.1, H - neck)]
    elif kind == 1:  # conical shoulder
        control += [(rn * 1.05, H - neck)]
    else:  # stepped shoulder
        mid = shoulder + 0.5 * (H - neck - shoulder)
        control += [(0.7 * R, mid - 0.004), (0.7 * R, mid), (rn * 1.05, H - neck)]
    control += [(rn, H - neck * 0.9), (rn, H - 0.003), (rn * 1.12, H - 0.002), (rn * 1.12, H)]
    wall = rng.uniform(0.0018, 0.0035)
    return box_centred(revolve(vessel_profile(_smooth_outer(control), wall, rng.uniform(0.004, 0.009))))


def bowl(rng: np.random.Generator) -> Mesh:
    """Bowl: wide shallow curved wall on a small flat base; axial."""
    Rt = rng.uniform(0.05, 0.10)
    H = rng.uniform(0.35, 0.7) * Rt
    Rb = rng.uniform(0.3, 0.6) * Rt
    bulge = rng.uniform(0.0, 0.5)
    phi = np.linspace(0.0, np.pi / 2, 8)
    curve = [(Rb + (Rt - Rb) * (np.sin(p) * (1 - bulge) + bulge * np.sin(p) ** 0.5),
              H * (1 - np.cos(p))) for p in phi]
    control = [(0.0, 0.0), *curve]
    wall = rng.uniform(0.002, 0.004)
    return box_centred(revolve(vessel_profile(_smooth_outer(control), wall, wall * rng.uniform(1.2, 2.0))))


def water_cup(rng: np.random.Generator) -> Mesh:
    """Water cup / tumbler: tapered straight or slightly curved wall, thick base; axial."""
    Rb = rng.uniform(0.022, 0.036)
    Rt = Rb * rng.uniform(1.0, 1.4)
    H = rng.uniform(0.07, 0.15)
    belly = rng.uniform(-0.1, 0.1) * Rb
    slope = (Rt - Rb) / H
    control = [(0.0, 0.0), (Rb - 0.004, 0.0), (Rb + 0.004 * slope, 0.004),
               (0.5 * (Rb + Rt) + belly, 0.5 * H), (Rt, H)]
    wall = rng.uniform(0.0015, 0.003)
    return box_centred(revolve(vessel_profile(_smooth_outer(control), wall, rng.uniform(0.004, 0.012))))


def wine_cup(rng: np.random.Generator) -> Mesh:
    """Stemmed glass: solid foot and stem, a bowl (tulip, flute or coupe); axial."""
    foot_r = rng.uniform(0.028, 0.042)
    foot_t = rng.uniform(0.003, 0.005)
    stem_r = rng.uniform(0.003, 0.005)
    stem_h = rng.uniform(0.04, 0.09)
    bowl_h = rng.uniform(0.05, 0.11)
    bowl_r = rng.uniform(0.028, 0.045)
    rim_r = bowl_r * rng.uniform(0.7, 1.0)
    z0 = foot_t + stem_h
    control = [(0.0, 0.0), (foot_r, 0.0), (foot_r, foot_t), (stem_r * 2.5, foot_t + 0.003),
               (stem_r, foot_t + 0.008), (stem_r, z0 - 0.004), (stem_r * 2.0, z0),
               (bowl_r, z0 + 0.45 * bowl_h), (rim_r, z0 + bowl_h)]
    wall = rng.uniform(0.0012, 0.0022)
    return box_centred(revolve(vessel_profile(_smooth_outer(control), wall, z0 + 0.006)))


def container(rng: np.random.Generator) -> Mesh:
    """Rounded rectangular container (superellipse section, walls, floor); two_fold symmetric."""
    a = rng.uniform(0.04, 0.09)
    # b / a at most 0.8: an almost square section would leave the x axis (the long side) ambiguous
    b = a * rng.uniform(*CONTAINER_RATIO)
    H = rng.uniform(0.04, 0.12)
    p = rng.uniform(3.0, 6.0)
    flare = rng.uniform(0.0, 0.012)
    control = [(0.0, 0.0), (a - flare - 0.004, 0.0), (a - flare, 0.004), (a - flare * 0.5, 0.5 * H), (a, H)]
    wall = rng.uniform(0.0015, 0.003)
    profile = vessel_profile(_smooth_outer(control), wall, rng.uniform(0.003, 0.006))
    ratio = b / a

    # "radius" r is measured along x; the ring keeps the wall thickness along both axes
    def ring(r: float) -> np.ndarray:
        return superellipse_ring(r, max(r - a * (1 - ratio), 1e-4), p, 64)

    return box_centred(revolve(profile, ring))


def handle(start: tuple[float, float], end: tuple[float, float], reach: float,
           radii: tuple[float, float]) -> Mesh:
    """Swept elliptical tube in the xz plane: a cubic Bezier from ``start`` (x, z) out to about
    ``reach`` beyond the farther end and back to ``end``, leaving and meeting the body along x.

    The ends are capped inside the wall, so the two solids only overlap within the glass.
    """
    t = np.linspace(0.0, 1.0, 40)[:, None]
    p0, p3 = np.array(start, float), np.array(end, float)
    far = max(p0[0], p3[0]) + reach * 1.33
    p1, p2 = np.array([far, p0[1]]), np.array([far, p3[1]])
    c = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    tangent = np.gradient(c, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    phi = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    rings = []
    for ci, ni in zip(c, normal, strict=True):
        xz = ci + radii[0] * np.cos(phi)[:, None] * ni
        rings.append(np.column_stack([xz[:, 0], radii[1] * np.sin(phi), xz[:, 1]]))
    stations = [np.array([c[0, 0], 0.0, c[0, 1]]), *rings, np.array([c[-1, 0], 0.0, c[-1, 1]])]
    return loft(stations)


@dataclass(frozen=True)
class TablewareRanges:
    """Uniform ranges of the tableware's shape parameters (lengths in metres, the rest as factors
    of the base radius or the height); the defaults are the rendered data sets' (docs/SYNTH.md).
    ``mug_belly`` None: a mug's belly is its base radius, and no number is drawn for it."""

    jug_p: float = 0.45
    radius: tuple[float, float] = (0.03, 0.045)
    mug_height: tuple[float, float] = (0.07, 0.11)
    jug_height: tuple[float, float] = (0.11, 0.18)
    mug_top: tuple[float, float] = (0.95, 1.15)
    jug_top: tuple[float, float] = (0.75, 0.95)
    mug_belly: tuple[float, float] | None = None
    jug_belly: tuple[float, float] = (1.05, 1.25)
    spout: tuple[float, float] = (0.25, 0.45)
    handle_low: tuple[float, float] = (0.15, 0.35)
    handle_high: tuple[float, float] = (0.7, 0.88)
    tube: tuple[float, float] = (0.003, 0.006)
    tube_width: tuple[float, float] = (0.005, 0.009)
    reach: tuple[float, float] = (0.018, 0.032)


DEFAULT_TABLEWARE = TablewareRanges()


def tableware(rng: np.random.Generator, ranges: TablewareRanges = DEFAULT_TABLEWARE) -> Mesh:
    """Handled tableware with no rotational symmetry: mugs, and jugs with a spout (handle at +x)."""
    return box_centred(merge(tableware_parts(rng, ranges)))


def tableware_parts(rng: np.random.Generator, ranges: TablewareRanges = DEFAULT_TABLEWARE) -> tuple[Mesh, Mesh]:
    """The body (its axis on z) and the handle of ``tableware``, before the box is centred."""
    r = ranges
    is_jug = rng.random() < r.jug_p
    Rb = rng.uniform(*r.radius)
    H = rng.uniform(*r.mug_height) if not is_jug else rng.uniform(*r.jug_height)
    Rt = Rb * (rng.uniform(*r.mug_top) if not is_jug else rng.uniform(*r.jug_top))
    if is_jug:
        mid = Rb * rng.uniform(*r.jug_belly)
    else:
        mid = Rb * (1.0 if r.mug_belly is None else rng.uniform(*r.mug_belly))
    control = [(0.0, 0.0), (Rb * 0.95, 0.0), (Rb, 0.004), (mid, 0.45 * H), (Rt, H)]
    wall = rng.uniform(0.002, 0.0035)
    outer = _smooth_outer(control)
    body = revolve(vessel_profile(outer, wall, rng.uniform(0.005, 0.01)))
    if is_jug:
        v = body.vertices.copy()
        theta = np.arctan2(v[:, 1], v[:, 0])
        dtheta = np.angle(np.exp(1j * (theta - np.pi)))
        lift = np.clip((v[:, 2] - 0.6 * H) / (0.4 * H), 0.0, None)
        v[:, :2] *= (1 + rng.uniform(*r.spout) * np.exp(-(dtheta / 0.35) ** 2) * lift**2)[:, None]
        body = Mesh(v, body.faces)
    z1, z2 = H * rng.uniform(*r.handle_low), H * rng.uniform(*r.handle_high)
    # caps at 3/4 of the wall depth: inside the glass across the tube's width on curved walls
    r1, r2 = np.interp([z1, z2], outer[:, 1], outer[:, 0]) - 0.75 * wall
    radii = (rng.uniform(*r.tube), rng.uniform(*r.tube_width))
    grip = handle((r1, z1), (r2, z2), rng.uniform(*r.reach), radii)
    return body, grip


#: One generator per category name of docs/SPEC.md §2.1.
GENERATORS: dict[str, Callable[[np.random.Generator], Mesh]] = {
    "bottle": bottle, "bowl": bowl, "container": container,
    "tableware": tableware, "water_cup": water_cup, "wine_cup": wine_cup,
}
