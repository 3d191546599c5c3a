"""Object meshes of the dataset layout: OBJ vertices and their tight axis-aligned box.

Only vertices are read: the box (its centre re-centres poses, docs/SPEC.md §1.5; its extents are the
object's size) depends on nothing else. Meshes are in metres (docs/SPEC.md §3.2).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError


def load_obj_vertices(path: str | Path) -> np.ndarray:
    """Vertices of a Wavefront OBJ file.

    Parameters
    ----------
    path : str or Path
        The ``.obj`` file. Lines ``v x y z [w]`` and ``v x y z r g b`` (vertex colours) are
        read; every other line (faces, normals, texture coordinates, comments) is ignored.

    Returns
    -------
    (V, 3) float64
        Vertex positions as written (metres by the dataset's convention).

    Raises
    ------
    DatasetError
        Missing or unreadable file, a malformed or non-finite vertex line (named by its line
        number), or no vertex at all.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing mesh file")
    try:
        # latin-1 decodes any byte: comments and material names need not be valid UTF-8.
        text = path.read_text(encoding="latin-1")
    except OSError as exc:
        raise DatasetError(path, f"cannot read: {exc}") from exc
    vertices = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0] != "v":
            continue
        try:
            xyz = [float(value) for value in fields[1:4]]
        except ValueError:
            xyz = []
        if len(xyz) != 3 or not all(np.isfinite(xyz)):
            raise DatasetError(path, f"line {number}: malformed vertex {line.strip()!r}")
        vertices.append(xyz)
    if not vertices:
        raise DatasetError(path, "no vertex ('v x y z') line in the file")
    return np.asarray(vertices, dtype=np.float64)


def vertices_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and full extents of the tight axis-aligned box of points.

    Parameters
    ----------
    vertices : (V, 3) float
        At least one point.

    Returns
    -------
    centre : (3,) float64
        ``(min + max) / 2`` per axis.
    extents : (3,) float64
        ``max - min`` per axis (full side lengths, the size of docs/SPEC.md §1.4).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    return (low + high) / 2.0, high - low


def mesh_box(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Centre and full extents (both (3,) float64, metres) of the tight box of an OBJ's vertices."""
    return vertices_box(load_obj_vertices(path))
