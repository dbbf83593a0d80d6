"""Triangle-mesh primitives with per-triangle material and class, and their merging.

Vertices are float64 metres in the coordinates of whatever object is being built
(object-local: x forward / along the facade, y left / away from the road, z up).
Winding is not relied on: the renderer turns every normal towards the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """``vertices`` (V, 3) float64; ``faces`` (F, 3) int64; ``material``/``klass`` (F,)
    uint8; ``group`` (V,) int8 animation group of each vertex (0 = rigid)."""

    vertices: np.ndarray
    faces: np.ndarray
    material: np.ndarray
    klass: np.ndarray
    group: np.ndarray

    @property
    def n_tris(self) -> int:
        return int(self.faces.shape[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def _mesh(v: np.ndarray, f: np.ndarray, material: int, klass: int, group: int) -> Mesh:
    nf = f.shape[0]
    return Mesh(
        vertices=np.asarray(v, dtype=np.float64),
        faces=np.asarray(f, dtype=np.int64),
        material=np.full(nf, material, np.uint8),
        klass=np.full(nf, klass, np.uint8),
        group=np.full(len(v), group, np.int8),
    )


_BOX_FACES = np.array([
    [0, 2, 1], [0, 3, 2],  # bottom
    [4, 5, 6], [4, 6, 7],  # top
    [0, 1, 5], [0, 5, 4],  # front y-
    [2, 3, 7], [2, 7, 6],  # back y+
    [1, 2, 6], [1, 6, 5],  # x+
    [3, 0, 4], [3, 4, 7],  # x-
])


def frustum(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float,
            material: int, klass: int, top_shrink: tuple[float, float, float, float] = (0, 0, 0, 0),
            group: int = 0) -> Mesh:
    """Axis-aligned box ``[x0,x1] x [y0,y1] x [z0,z1]`` whose top face is moved inwards by
    ``top_shrink = (dx0, dx1, dy0, dy1)`` (a tapered cabin when non-zero)."""
    a0, a1, b0, b1 = top_shrink
    v = np.array([
        [x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
        [x0 + a0, y0 + b0, z1], [x1 - a1, y0 + b0, z1], [x1 - a1, y1 - b1, z1],
        [x0 + a0, y1 - b1, z1],
    ])
    return _mesh(v, _BOX_FACES, material, klass, group)


def box(center: tuple[float, float, float], size: tuple[float, float, float], material: int,
        klass: int, group: int = 0) -> Mesh:
    """Axis-aligned box of ``size = (lx, ly, lz)`` centred at ``center``."""
    (cx, cy, cz), (lx, ly, lz) = center, size
    return frustum(cx - lx / 2, cx + lx / 2, cy - ly / 2, cy + ly / 2, cz - lz / 2, cz + lz / 2,
                   material, klass, group=group)


def cylinder(center: tuple[float, float, float], radius: float, length: float, axis: str,
             material: int, klass: int, segments: int = 12, group: int = 0,
             radius_top: float | None = None) -> Mesh:
    """Capped cylinder (or cone frustum with ``radius_top``) along ``axis`` ('x', 'y' or 'z')."""
    rt = radius if radius_top is None else radius_top
    ang = np.arange(segments) * (2 * math.pi / segments)
    ring0 = np.stack([np.cos(ang) * radius, np.sin(ang) * radius, np.full(segments, -length / 2)], 1)
    ring1 = np.stack([np.cos(ang) * rt, np.sin(ang) * rt, np.full(segments, length / 2)], 1)
    v = np.concatenate([ring0, ring1, [[0, 0, -length / 2]], [[0, 0, length / 2]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    c0, c1 = 2 * segments, 2 * segments + 1
    caps = np.concatenate([np.stack([np.full(segments, c0), j, i], 1),
                           np.stack([np.full(segments, c1), i + segments, j + segments], 1)])
    perm = {"z": [0, 1, 2], "x": [2, 0, 1], "y": [1, 2, 0]}[axis]
    v = v[:, perm] + np.asarray(center, dtype=np.float64)
    return _mesh(v, np.concatenate([side, caps]), material, klass, group)


def _icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + math.sqrt(5)) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    def mid(a: int, b: int, cache: dict[tuple[int, int], int]) -> int:
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            cache[key] = len(verts) - 1
        return cache[key]

    for _ in range(subdiv):
        cache: dict[tuple[int, int], int] = {}
        nf = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b, cache), mid(b, c, cache), mid(c, a, cache)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = nf
    return np.array(verts), np.array(faces, dtype=np.int64)


_ICO = {s: _icosphere(s) for s in (0, 1)}


def sphere(center: tuple[float, float, float], radius: float | tuple[float, float, float],
           material: int, klass: int, subdiv: int = 1, group: int = 0,
           jitter: np.ndarray | None = None) -> Mesh:
    """Icosphere (20 or 80 triangles); ``radius`` may be per axis (an ellipsoid);
    ``jitter`` (V,) scales each vertex radially (irregular tree crowns)."""
    v, f = _ICO[subdiv]
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (3,))
    vv = v * r
    if jitter is not None:
        vv = vv * jitter[:, None]
    return _mesh(vv + np.asarray(center, dtype=np.float64), f, material, klass, group)


def n_sphere_vertices(subdiv: int) -> int:
    return int(_ICO[subdiv][0].shape[0])


def merge(parts: list[Mesh]) -> Mesh:
    """Concatenate meshes (faces re-indexed)."""
    offs = np.cumsum([0] + [p.vertices.shape[0] for p in parts[:-1]])
    return Mesh(
        vertices=np.concatenate([p.vertices for p in parts]),
        faces=np.concatenate([p.faces + o for p, o in zip(parts, offs, strict=True)]),
        material=np.concatenate([p.material for p in parts]),
        klass=np.concatenate([p.klass for p in parts]),
        group=np.concatenate([p.group for p in parts]),
    )


def transform(mesh: Mesh, yaw: float, origin: tuple[float, float, float]) -> Mesh:
    """The mesh rotated by ``yaw`` about z and translated to ``origin``."""
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Mesh(mesh.vertices @ r.T + np.asarray(origin, dtype=np.float64), mesh.faces,
                mesh.material, mesh.klass, mesh.group)
