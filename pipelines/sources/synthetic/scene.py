"""The static world: road surface, kerbs and footpaths, ground, buildings with shop
signs, compound walls, poles and trees, as one triangle mesh with per-triangle
material, class and object.

Objects carry a local frame (origin, yaw about z) that anchors their textures, a
colour pair and a seed. Road-like strips (road, footpath tops, kerb faces) carry
per-vertex road coordinates ``(s, d, road width, marking opacity)`` instead.
Placement keeps every building, wall, tree trunk and pole off the road corridor
(checked against the whole centreline, so sharp turns are safe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import pipelines.sources.synthetic.meshes as mh
from pipelines.contracts.classes import CLASS_ID
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.road import Road
from pipelines.sources.synthetic.textures import M, srgb

FOOTPATH_HEIGHT = 0.15  # kerb height, metres
GROUND_Z = -0.02  # the ground plane sits just below the road surface

_FACADE_COLOURS = [(235, 215, 150), (230, 180, 170), (170, 200, 220), (190, 215, 170),
                   (235, 232, 222), (240, 225, 195), (225, 160, 100), (200, 200, 195),
                   (180, 160, 200), (245, 200, 120)]
_SIGN_COLOURS = [(200, 30, 30), (30, 60, 170), (240, 200, 30), (30, 140, 60), (240, 240, 240),
                 (20, 20, 20), (230, 110, 20)]
_WALL_COLOURS = [(190, 185, 175), (215, 200, 170), (170, 165, 160), (200, 150, 120)]


@dataclass
class StaticWorld:
    """Static geometry. ``vertices`` (V, 3) float32; ``faces`` (F, 3) uint32;
    ``material``/``klass`` (F,) uint8; ``obj`` (F,) int32; ``uv`` (V, 4) float32;
    object table: ``origin`` (O, 3), ``yaw`` (O,), ``colour``/``colour2`` (O, 3), ``seed`` (O,)."""

    vertices: np.ndarray
    faces: np.ndarray
    material: np.ndarray
    klass: np.ndarray
    obj: np.ndarray
    uv: np.ndarray
    origin: np.ndarray
    yaw: np.ndarray
    colour: np.ndarray
    colour2: np.ndarray
    seed: np.ndarray
    counts: dict[str, int]


class _Builder:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.cls: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.nv = 0
        self.objects: list[tuple] = []

    def new_object(self, origin, yaw, colour, colour2, seed) -> int:
        self.objects.append((np.asarray(origin, float), float(yaw), np.asarray(colour, np.float32),
                             np.asarray(colour2, np.float32), int(seed)))
        return len(self.objects) - 1

    def add(self, mesh: mh.Mesh, obj: int, uv: np.ndarray | None = None) -> None:
        n = mesh.vertices.shape[0]
        self.v.append(mesh.vertices)
        self.f.append(mesh.faces + self.nv)
        self.mat.append(mesh.material)
        self.cls.append(mesh.klass)
        self.obj.append(np.full(mesh.n_tris, obj, np.int32))
        self.uv.append(np.zeros((n, 4), np.float32) if uv is None else uv.astype(np.float32))
        self.nv += n

    def add_local(self, mesh: mh.Mesh, obj: int) -> None:
        """Add a mesh given in the frame of object ``obj``."""
        o, yaw = self.objects[obj][0], self.objects[obj][1]
        self.add(mh.transform(mesh, yaw, tuple(o)), obj)

    def strip(self, p_a: np.ndarray, p_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
              material: int, klass: int, obj: int) -> None:
        """Quad strip between two polylines (n, 3) with per-vertex uv (n, 4)."""
        n = p_a.shape[0]
        if n < 2:
            return
        i = np.arange(n - 1)
        faces = np.concatenate([np.stack([i, i + 1, n + i], 1), np.stack([i + 1, n + i + 1, n + i], 1)])
        mesh = mh.Mesh(np.concatenate([p_a, p_b]), faces, np.full(faces.shape[0], material, np.uint8),
                       np.full(faces.shape[0], klass, np.uint8), np.zeros(2 * n, np.int8))
        self.add(mesh, obj, np.concatenate([uv_a, uv_b]))

    def build(self, counts: dict[str, int]) -> StaticWorld:
        o = self.objects
        return StaticWorld(
            vertices=np.concatenate(self.v).astype(np.float32),
            faces=np.concatenate(self.f).astype(np.uint32),
            material=np.concatenate(self.mat),
            klass=np.concatenate(self.cls),
            obj=np.concatenate(self.obj),
            uv=np.concatenate(self.uv),
            origin=np.stack([x[0] for x in o]),
            yaw=np.array([x[1] for x in o]),
            colour=np.stack([x[2] for x in o]).astype(np.float32),
            colour2=np.stack([x[3] for x in o]).astype(np.float32),
            seed=np.array([x[4] for x in o], np.int64),
            counts=counts,
        )


def _road_points(road: Road, s: np.ndarray, d: np.ndarray, z: float | np.ndarray) -> np.ndarray:
    x, y = road.to_world(s, d)
    return np.stack([x, y, np.broadcast_to(z, x.shape)], 1)


def _uv(s: np.ndarray, d: np.ndarray, w: np.ndarray, aux: np.ndarray | float = 0.0) -> np.ndarray:
    return np.stack([s, d, w, np.broadcast_to(aux, s.shape)], 1)


def _pick(rng: np.random.Generator, palette: list) -> np.ndarray:
    return srgb(palette[int(rng.integers(len(palette)))])


def build_static(cfg: WorldConfig, road: Road, rng: np.random.Generator) -> StaticWorld:
    """Build the static mesh along the whole road (see module docstring)."""
    b = _Builder()
    counts = {"buildings": 0, "walls": 0, "signboards": 0, "trees": 0, "poles": 0}
    road_obj = b.new_object((0, 0, 0), 0.0, (0, 0, 0), (0, 0, 0), 1)
    L = road.length
    s = np.append(np.arange(0.0, L, 1.0), L)
    w = road.width_at(s)
    paint_on, paint = road.markings.lookup(s)
    b.strip(_road_points(road, s, w / 2, 0.0), _road_points(road, s, -w / 2, 0.0),
            _uv(s, w / 2, w, paint), _uv(s, -w / 2, w, paint), M.ASPHALT, CLASS_ID["road"], road_obj)

    fpw, kh = cfg.footpath_width_m, FOOTPATH_HEIGHT
    for side, iv in ((1.0, road.footpath_left), (-1.0, road.footpath_right)):
        for a, e in zip(iv.start, iv.end, strict=True):
            a, e = max(float(a), 0.0), min(float(e), L)
            if e - a < 2.0:
                continue
            ss = np.append(np.arange(a, e, 1.0), e)
            ww = road.width_at(ss)
            d_in, d_out = side * ww / 2, side * (ww / 2 + fpw)
            b.strip(_road_points(road, ss, d_in, kh), _road_points(road, ss, d_out, kh),
                    _uv(ss, d_in, ww), _uv(ss, d_out, ww), M.PAVING, CLASS_ID["footpath"], road_obj)
            b.strip(_road_points(road, ss, d_in, 0.0), _road_points(road, ss, d_in, kh),
                    _uv(ss, d_in, ww), _uv(ss, d_in, ww), M.KERB, CLASS_ID["footpath"], road_obj)

    # ground plane around everything
    lo = np.array([road.x.min(), road.y.min()]) - 500.0
    hi = np.array([road.x.max(), road.y.max()]) + 500.0
    g = b.new_object((0, 0, 0), 0.0, (0, 0, 0), (0, 0, 0), 2)
    quad = mh.Mesh(np.array([[lo[0], lo[1], GROUND_Z], [hi[0], lo[1], GROUND_Z],
                             [hi[0], hi[1], GROUND_Z], [lo[0], hi[1], GROUND_Z]]),
                   np.array([[0, 1, 2], [0, 2, 3]]), np.full(2, M.GROUND, np.uint8),
                   np.full(2, CLASS_ID["background"], np.uint8), np.zeros(4, np.int8))
    b.add(quad, g)

    for side in (1.0, -1.0):
        _frontage(b, cfg, road, rng, side, counts)
        _trees(b, cfg, road, rng, side, counts)
        _poles(b, cfg, road, rng, side, counts)
    return b.build(counts)


def _local_frame(road: Road, s_mid: float, side: float, setback: float):
    """Origin and yaw of an object whose local x runs along the road and local +y points
    away from it, on ``side`` at lateral distance ``setback``."""
    x, y = road.to_world(np.array([s_mid]), np.array([side * setback]))
    yaw = float(road.heading_at(np.array([s_mid]))[0]) + (0.0 if side > 0 else math.pi)
    return np.array([x[0], y[0], 0.0]), yaw


def _clear(road: Road, origin: np.ndarray, yaw: float, x0: float, x1: float, y0: float,
           y1: float, need: float) -> bool:
    """True if the local rectangle keeps at least ``need`` metres from the kerbs."""
    gx, gy = np.meshgrid(np.linspace(x0, x1, 6), np.linspace(y0, y1, 4))
    c, s = math.cos(yaw), math.sin(yaw)
    wx = origin[0] + c * gx - s * gy
    wy = origin[1] + s * gx + c * gy
    return bool(np.all(road.clearance(wx.ravel(), wy.ravel()) >= need))


def _frontage(b: _Builder, cfg: WorldConfig, road: Road, rng: np.random.Generator, side: float,
              counts: dict[str, int]) -> None:
    """Buildings (with shop signs and roof hoardings), compound walls and open gaps."""
    fpw = cfg.footpath_width_m
    s = float(rng.uniform(0, 5))
    bclass = CLASS_ID["building"]
    while s < road.length - 5:
        r = rng.uniform()
        if r < cfg.building_density:
            front = float(rng.uniform(6.0, 18.0))
            s_mid = s + front / 2
            wm = float(road.width_at(np.array([s_mid]))[0])
            depth = float(rng.uniform(8.0, 16.0))
            storeys = int(min(1 + rng.geometric(0.45), 6))
            height = storeys * 3.2 + float(rng.uniform(0.3, 1.2))
            placed = False
            for shrink, extra in ((1.0, 0.0), (0.7, 1.5), (0.45, 3.0)):
                f = front * shrink - 0.4
                setback = wm / 2 + fpw + float(rng.uniform(0.3, 2.5)) + extra
                origin, yaw = _local_frame(road, s_mid, side, setback)
                if _clear(road, origin, yaw, -f / 2, f / 2, -0.3, depth, fpw + 0.2):
                    placed = True
                    break
            if placed:
                obj = b.new_object(origin, yaw, _pick(rng, _FACADE_COLOURS), (0, 0, 0),
                                   rng.integers(1, 2**31 - 1))
                b.add_local(mh.frustum(-f / 2, f / 2, 0.0, depth, 0.0, height, M.FACADE, bclass), obj)
                counts["buildings"] += 1
                if rng.uniform() < 0.65:
                    sg = b.new_object(origin, yaw, _pick(rng, _SIGN_COLOURS), _pick(rng, _SIGN_COLOURS),
                                      rng.integers(1, 2**31 - 1))
                    sw = f * float(rng.uniform(0.5, 0.95))
                    b.add_local(mh.frustum(-sw / 2, sw / 2, -0.14, 0.0, 2.7, 3.5, M.SIGNBOARD, bclass), sg)
                    counts["signboards"] += 1
                if storeys >= 2 and rng.uniform() < 0.2:
                    hg = b.new_object(origin, yaw, _pick(rng, _SIGN_COLOURS), _pick(rng, _SIGN_COLOURS),
                                      rng.integers(1, 2**31 - 1))
                    hw = min(f * 0.7, 8.0)
                    b.add_local(mh.frustum(-hw / 2, hw / 2, 0.4, 0.55, height + 0.5, height + 3.0,
                                           M.SIGNBOARD, bclass), hg)
                    b.add_local(mh.box((0.0, 0.6, height + 0.25), (0.15, 0.15, 0.5), M.METAL, bclass), hg)
                    counts["signboards"] += 1
            s += front + float(rng.uniform(0.0, 2.5))
            continue
        length = float(rng.uniform(5.0, 25.0))
        if rng.uniform() < 0.6:
            s_mid = s + length / 2
            wm = float(road.width_at(np.array([s_mid]))[0])
            setback = wm / 2 + fpw + float(rng.uniform(0.1, 1.2))
            origin, yaw = _local_frame(road, s_mid, side, setback)
            f = length - 0.5
            if _clear(road, origin, yaw, -f / 2, f / 2, 0.0, 0.25, fpw):
                obj = b.new_object(origin, yaw, _pick(rng, _WALL_COLOURS), (0, 0, 0),
                                   rng.integers(1, 2**31 - 1))
                b.add_local(mh.frustum(-f / 2, f / 2, 0.0, 0.25, 0.0, float(rng.uniform(1.6, 2.6)),
                                       M.WALL, bclass), obj)
                counts["walls"] += 1
        s += length


def _positions(rng: np.random.Generator, length: float, spacing: float) -> list[float]:
    out, s = [], float(rng.uniform(0, spacing))
    while s < length - 2:
        out.append(s)
        s += spacing * float(rng.uniform(0.4, 1.6))
    return out


def _trees(b: _Builder, cfg: WorldConfig, road: Road, rng: np.random.Generator, side: float,
           counts: dict[str, int]) -> None:
    veg = CLASS_ID["vegetation"]
    nv = mh.n_sphere_vertices(1)
    for s0 in _positions(rng, road.length, cfg.tree_spacing_m):
        wm = float(road.width_at(np.array([s0]))[0])
        d = wm / 2 + cfg.footpath_width_m * float(rng.uniform(0.65, 0.9))
        origin, yaw = _local_frame(road, s0, side, d)
        if road.clearance(origin[:1], origin[1:2])[0] < cfg.footpath_width_m * 0.5:
            continue
        shade = float(rng.uniform(0.7, 1.2))
        obj = b.new_object(origin, yaw, srgb((60, 110, 40)) * shade, (0, 0, 0), rng.integers(1, 2**31 - 1))
        th = float(rng.uniform(2.6, 4.0))
        b.add_local(mh.cylinder((0, 0, th / 2), float(rng.uniform(0.16, 0.3)), th, "z", M.BARK, veg,
                                segments=9, radius_top=0.14), obj)
        r = float(rng.uniform(1.5, 2.6))
        for _ in range(int(rng.integers(2, 4))):
            c = (float(rng.uniform(-0.8, 0.8)), float(rng.uniform(0.0, 0.9)), th + r * float(rng.uniform(0.4, 0.9)))
            rr = (r * float(rng.uniform(0.75, 1.1)), r * float(rng.uniform(0.75, 1.1)), r * float(rng.uniform(0.6, 0.9)))
            b.add_local(mh.sphere(c, rr, M.LEAVES, veg, jitter=rng.uniform(0.8, 1.2, nv)), obj)
        counts["trees"] += 1


def _poles(b: _Builder, cfg: WorldConfig, road: Road, rng: np.random.Generator, side: float,
           counts: dict[str, int]) -> None:
    pc = CLASS_ID["pole"]
    for s0 in _positions(rng, road.length, cfg.pole_spacing_m):
        wm = float(road.width_at(np.array([s0]))[0])
        origin, yaw = _local_frame(road, s0, side, wm / 2 + 0.35)
        if road.clearance(origin[:1], origin[1:2])[0] < 0.2:
            continue
        obj = b.new_object(origin, yaw, (0.5, 0.5, 0.5), _pick(rng, _SIGN_COLOURS), rng.integers(1, 2**31 - 1))
        h = float(rng.uniform(7.0, 9.5))
        r = float(rng.uniform(0.1, 0.14))
        b.add_local(mh.cylinder((0, 0, h / 2), r, h, "z", M.POLE, pc, segments=8, radius_top=r * 0.7), obj)
        if rng.uniform() < 0.5:  # electric pole cross-arm
            b.add_local(mh.box((0.0, 0.0, h - 0.6), (1.8, 0.1, 0.1), M.METAL, pc), obj)
        else:  # street light over the road
            b.add_local(mh.box((0.0, -0.9, h - 0.2), (0.08, 1.8, 0.08), M.METAL, pc), obj)
            b.add_local(mh.box((0.0, -1.8, h - 0.32), (0.25, 0.5, 0.15), M.METAL, pc), obj)
        counts["poles"] += 1
