"""Procedural textures: albedo as a function of the 3-D hit point.

Every material is a function of object-anchored coordinates, so a texture moves with
its object: road-like strips use ``(s, d)`` road coordinates interpolated from their
vertices; every other object uses its local frame (origin + yaw). Patterns are value
noise (hashed integer lattice, smooth interpolation), bricks, tiles, windows,
signboards, stripes and number plates.

Anti-aliasing: each pattern fades to its mean where its cell size drops below a few
pixels (``fp`` = metres covered by one pixel at the hit), so distant surfaces do not
flicker from frame to frame and corners track like on real video.

Colours are linear RGB floats in [0, 1]; :func:`srgb` converts 8-bit display constants.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class M(IntEnum):
    """Material ids (one per triangle). The road-like strips that use road coordinates
    (ASPHALT, PAVING, KERB) have the lowest ids: the renderer relies on it."""

    ASPHALT = 1
    PAVING = 2
    KERB = 3
    GROUND = 4
    FACADE = 5
    WALL = 6
    SIGNBOARD = 7
    POLE = 8
    BARK = 9
    LEAVES = 10
    BODY = 11
    CABIN = 12
    TYRE = 13
    CANOPY = 14
    SKIN = 15
    SHIRT = 16
    TROUSERS = 17
    HELMET = 18
    METAL = 19
    BUS = 20
    CARGO = 21


def srgb(c: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """8-bit display colour(s) -> linear RGB float32 (the inverse of the camera's
    gamma-2 response, so a lit surface shows about its nominal colour)."""
    return (np.asarray(c, dtype=np.float32) / np.float32(255.0)) ** 2


@dataclass
class Hits:
    """The pixels of one material. All arrays have M rows.

    ``pl``: object-local hit points (M, 3) m; ``nl``: object-local unit normals facing the
    camera; ``uv``: (M, 4) strip coordinates (s, d, road width, aux) for road-like strips;
    ``colour``/``colour2``: (M, 3) object colours; ``seed``: (M,) int64 object seeds;
    ``fp``: (M,) metres per pixel at the hit; ``pothole_density``: the world's setting.
    For road-like strips ``uv[:, 3]`` carries the marking paint opacity (0 = none).
    """

    pl: np.ndarray
    nl: np.ndarray
    uv: np.ndarray
    colour: np.ndarray
    colour2: np.ndarray
    seed: np.ndarray
    fp: np.ndarray
    pothole_density: float = 1.0

    def __len__(self) -> int:
        return int(self.fp.shape[0])


# --- hashing and noise ----------------------------------------------------------


def hash2(i: np.ndarray, j: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """uint32 hash of integer lattice coordinates (and a seed)."""
    h = (np.asarray(i, np.int64) * 0x8DA6B343 + np.asarray(j, np.int64) * 0xD8163841
         + np.asarray(seed, np.int64) * 0xCB1AB31F) & 0xFFFFFFFF
    h = h.astype(np.uint32)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h


def rand2(i: np.ndarray, j: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """Uniform [0, 1) float32 per lattice cell."""
    return (hash2(i, j, seed) >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


_TABLE_N = 512
_TABLE = np.random.default_rng(20240531).random((_TABLE_N, _TABLE_N)).astype(np.float32)
_COLS = 1024  # cv2.remap wants both map dimensions below 32767


def vnoise(u: np.ndarray, v: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """Value noise in [0, 1] on the unit lattice: a fixed 512x512 random table
    (period 512 cells), bilinearly interpolated by ``cv2.remap``; ``seed`` (scalar or
    per point) shifts the table so different seeds look unrelated."""
    import cv2

    u = np.asarray(u, np.float32).ravel()
    v = np.asarray(v, np.float32).ravel()
    n = u.shape[0]
    if n == 0:
        return np.zeros(0, np.float32)
    if np.ndim(seed) == 0:
        h = int(hash2(np.array([int(seed)]), np.array([0]), 0)[0])
        du, dv = np.float32(h & 511), np.float32((h >> 9) & 511)
    else:
        h = hash2(seed, 0, 0)
        du = (h & np.uint32(511)).astype(np.float32)
        dv = ((h >> np.uint32(9)) & np.uint32(511)).astype(np.float32)
    rows = -(-n // _COLS)
    mu = np.empty(rows * _COLS, np.float32)
    mv = np.empty(rows * _COLS, np.float32)
    np.add(u, du, out=mu[:n])
    np.add(v, dv, out=mv[:n])
    mu[n:] = 0.0
    mv[n:] = 0.0
    out = cv2.remap(_TABLE, mu.reshape(rows, _COLS), mv.reshape(rows, _COLS), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.ravel()[:n]


def lod(cell: float | np.ndarray, fp: np.ndarray, px: float = 2.5) -> np.ndarray:
    """Weight in [0, 1] of a pattern with cell size ``cell`` (m): 1 when the cell spans
    more than ``2 px`` pixels, 0 below ``px / 2``."""
    r = np.asarray(cell, np.float32) / np.maximum(fp, 1e-6).astype(np.float32)
    return np.clip((r - px / 2) / (1.5 * px), 0.0, 1.0)


def fbm(u: np.ndarray, v: np.ndarray, fp: np.ndarray, scale: float, octaves: int,
        seed: np.ndarray | int) -> np.ndarray:
    """Fractal noise, zero mean, roughly in [-0.5, 0.5]; octave ``o`` has cell
    ``scale / 2**o`` metres and is faded out where it would alias (and only evaluated
    where it is not)."""
    u = np.asarray(u, np.float32)
    v = np.asarray(v, np.float32)
    out = np.zeros(u.shape, np.float32)
    amp, cell, norm = 1.0, scale, 0.0
    seed = np.asarray(seed)
    for o in range(octaves):
        w = lod(cell, fp)
        live = np.flatnonzero(w > 0)
        if live.size == u.size:
            out += (vnoise(u / cell, v / cell, seed + 101 * o) - 0.5) * (w * amp)
        elif live.size:
            sd = seed if seed.ndim == 0 else seed[live]
            out[live] += (vnoise(u[live] / cell, v[live] / cell, sd + 101 * o) - 0.5) * (w[live] * amp)
        norm += amp
        amp *= 0.55
        cell *= 0.5
    return out / np.float32(norm * 0.5)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, np.float32)
    if t.ndim == 1 and a.ndim == 2:
        t = t[:, None]
    return a + (b - a) * t


def _grid_line(x: np.ndarray, period: float, width: float, fp: np.ndarray) -> np.ndarray:
    """1 on lines of ``width`` every ``period`` (m), anti-aliased by LOD to the coverage."""
    f = np.mod(x, period)
    on = ((f < width) | (f > period - 1e-9)).astype(np.float32)
    w = lod(width * 2.0, fp, px=1.5)
    return on * w + (width / period) * (1 - w)


def planar(h: Hits) -> tuple[np.ndarray, np.ndarray]:
    """2-D coordinates on the face: the two local axes orthogonal to the dominant normal axis."""
    n = np.abs(h.nl)
    p = h.pl
    zdom = (n[:, 2] >= n[:, 0]) & (n[:, 2] >= n[:, 1])
    xdom = (n[:, 0] > n[:, 1]) & ~zdom
    u = np.where(zdom, p[:, 0], np.where(xdom, p[:, 1], p[:, 0]))
    v = np.where(zdom, p[:, 1], p[:, 2])
    return u, v


def _grey(v: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(v, np.float32)[:, None], 3, axis=1)


# --- materials ---------------------------------------------------------------------


def _pothole_field(s: np.ndarray, d: np.ndarray, density: float
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Where potholes may be: candidate indices, their field value and the threshold
    above which the asphalt is a hole (road coordinates s, d in metres)."""
    ph = vnoise(s / 1.3, d / 1.3, 16)
    thr = 1.08 - 0.06 * density + (0.5 if density == 0 else 0.0)
    cand = np.flatnonzero(ph > thr - 0.17)
    pc = ph[cand] + 0.12 * vnoise(s[cand] / 0.3, d[cand] / 0.3, 17) if cand.size else ph[cand]
    return cand, pc, thr


def pothole_mask(s: np.ndarray, d: np.ndarray, density: float) -> np.ndarray:
    """True where the asphalt texture draws a pothole's hole at road coordinates
    ``(s, d)`` (metres, arrays of one shape), for the world's ``pothole_density``."""
    s = np.asarray(s, np.float64).ravel()
    d = np.broadcast_to(np.asarray(d, np.float64), s.shape).ravel()
    out = np.zeros(s.shape[0], bool)
    cand, pc, thr = _pothole_field(s, d, float(density))
    out[cand[pc > thr]] = True
    return out


def asphalt(h: Hits) -> np.ndarray:
    s, d, w = h.uv[:, 0], h.uv[:, 1], h.uv[:, 2]
    fp = h.fp
    stains = fbm(s, d, fp, 6.0, 3, 11)
    g = 0.15 + 0.07 * stains + 0.06 * fbm(s, d, fp, 0.35, 4, 12)
    dens = float(h.pothole_density)
    off = 0.5 if dens == 0 else 0.0
    # tar patches and repairs (lighter or darker by patch)
    patch = np.flatnonzero(vnoise(s / 5.0, d / 5.0, 13) + 0.1 * stains
                           > 0.86 + 0.08 * (1 - min(dens, 2.0) / 2.0) + off)
    if patch.size:
        light = rand2(np.floor(s[patch] / 5.0), np.floor(d[patch] / 5.0), 15) > 0.5
        g[patch] *= np.where(light, 1.55, 0.6)
    # loose stones and tar spots, sharp-edged (corners to track near the car)
    near = np.flatnonzero(fp < 0.06)
    if near.size:
        sn, dn = s[near], d[near]
        ci, cj = np.floor(sn / 0.3), np.floor(dn / 0.3)
        r = rand2(ci, cj, 21)
        k = np.flatnonzero(r > 0.82)
        if k.size:
            ox = 0.08 + 0.14 * rand2(ci[k], cj[k], 22)
            oy = 0.08 + 0.14 * rand2(ci[k], cj[k], 23)
            disc = (sn[k] - ci[k] * 0.3 - ox) ** 2 + (dn[k] - cj[k] * 0.3 - oy) ** 2 < 0.0049
            k, rk = near[k[disc]], r[k[disc]]
            wgt = lod(0.14, fp[k])
            g[k] += (np.where(rk > 0.91, g[k] * 0.45, g[k] * 1.6 + 0.02) - g[k]) * wgt
    # cracks along a noise iso-line, on some stretches
    cracked = np.flatnonzero((vnoise(s / 25.0, d / 25.0, 25) > 0.45) & (fp < 0.05))
    if cracked.size:
        cr = vnoise(s[cracked] / 2.5, d[cracked] / 2.5, 24)
        k = cracked[np.abs(cr - 0.5) < 0.012]
        g[k] *= 1.0 - 0.65 * lod(0.1, fp[k])
    # potholes: dark irregular holes with a lighter broken rim
    cand, pc, thr = _pothole_field(s, d, dens)
    if cand.size:
        hole, rim = cand[pc > thr], cand[(pc > thr - 0.05) & (pc <= thr)]
        g[rim] = g[rim] * 1.4 + 0.03
        g[hole] = 0.05 + 0.1 * (pc[pc > thr] - thr)
    col = _grey(g) * np.array([1.0, 0.98, 0.95], np.float32)
    # faded markings: a dashed centre line where the road layout says so
    dash = np.flatnonzero((np.abs(d) < 0.07) & (h.uv[:, 3] > 0) & (np.mod(s, 6.0) < 3.0))
    if dash.size:
        worn = np.clip(h.uv[dash, 3] * (0.9 + 2.0 * stains[dash]), 0, 1) * lod(0.14, fp[dash], px=1.5)
        col[dash] += (np.array([0.65, 0.65, 0.6], np.float32) - col[dash]) * worn[:, None]
    # dust near the kerbs
    edge = np.flatnonzero(np.abs(d) > w / 2 - 1.0)
    if edge.size:
        dust = np.clip((np.abs(d[edge]) - (w[edge] / 2 - 1.0)) / 0.8 * (0.6 + stains[edge]), 0, 1)
        col[edge] += (srgb((150, 135, 115)) - col[edge]) * dust[:, None]
    return col


def paving(h: Hits) -> np.ndarray:
    s, d = h.uv[:, 0], h.uv[:, 1]
    fp = h.fp
    style = rand2(np.floor(s / 60.0), np.sign(d), 31)
    tint = np.where(style[:, None] < 0.5, srgb((150, 145, 140)), srgb((160, 110, 95)))
    ti, tj = np.floor(s / 0.4), np.floor(d / 0.4)
    var = 0.75 + 0.5 * rand2(ti, tj, 32)
    col = tint * (var * lod(0.4, fp) + (1 - lod(0.4, fp)))[:, None]
    col *= (1 + 0.5 * fbm(s, d, fp, 2.0, 3, 33))[:, None]
    grout = np.maximum(_grid_line(s, 0.4, 0.03, fp), _grid_line(d, 0.4, 0.03, fp))
    col = _mix(col, srgb((70, 65, 60)), grout)
    broken = vnoise(s / 1.5, d / 1.5, 34) > 0.85
    col[broken] = srgb((95, 80, 65)) * (1 + 0.6 * fbm(s[broken], d[broken], fp[broken], 0.3, 2, 35))[:, None]
    return col


def kerb(h: Hits) -> np.ndarray:
    s = h.uv[:, 0]
    fp = h.fp
    style = rand2(np.floor(s / 40.0), np.sign(h.uv[:, 1]), 41)
    stripe = np.mod(np.floor(s / 1.0), 2) == 0
    light = np.where(style[:, None] < 0.4, srgb((235, 235, 230)),
                     np.where(style[:, None] < 0.7, srgb((230, 190, 40)), srgb((160, 158, 150))))
    dark = np.where(style[:, None] < 0.7, srgb((25, 25, 25)), srgb((140, 138, 130)))
    w = lod(1.0, fp)[:, None]
    col = np.where(stripe[:, None], light, dark) * w + (light + dark) / 2 * (1 - w)
    return col * (0.8 + 0.6 * fbm(s, h.pl[:, 2] * 3, fp, 0.5, 3, 42))[:, None]


def ground(h: Hits) -> np.ndarray:
    x, y = h.pl[:, 0], h.pl[:, 1]
    fp = h.fp
    col = srgb((120, 105, 85)) * (1 + 0.7 * fbm(x, y, fp, 4.0, 5, 51))[:, None]
    grass = vnoise(x / 9.0, y / 9.0, 52) > 0.62
    col[grass] = srgb((80, 100, 45)) * (1 + 0.8 * fbm(x[grass], y[grass], fp[grass], 0.6, 3, 53))[:, None]
    speck = (rand2(np.floor(x / 0.12), np.floor(y / 0.12), 54) > 0.9) * lod(0.12, fp)
    return _mix(col, srgb((175, 165, 150)), speck)


def _facade_coords(h: Hits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(horizontal, vertical) facade coordinates and a mask of the street-facing face."""
    n = np.abs(h.nl)
    front = (n[:, 1] >= n[:, 0]) & (n[:, 1] >= n[:, 2])
    a = np.where(front, h.pl[:, 0], h.pl[:, 1])
    return a, h.pl[:, 2], front


def facade(h: Hits) -> np.ndarray:
    a, z, front = _facade_coords(h)
    fp, seed = h.fp, h.seed
    base = h.colour.copy()
    style = rand2(seed, 0, 61)
    # bricks on some buildings
    brick = np.flatnonzero(style < 0.3)
    if brick.size:
        ab, zb, fb = a[brick], z[brick], fp[brick]
        row = np.floor(zb / 0.085)
        shift = ab + 0.11 * np.mod(row, 2)
        w = lod(0.085, fb)
        tone = 0.95 + (0.5 * rand2(row, np.floor(shift / 0.22), seed[brick]) - 0.25) * w
        mort = np.maximum(_grid_line(zb, 0.085, 0.012, fb), _grid_line(shift, 0.22, 0.012, fb))
        base[brick] = _mix(srgb((150, 70, 50)) * tone[:, None], srgb((175, 165, 150)), mort)
    # tiled cladding on some buildings
    tiled = np.flatnonzero((style >= 0.3) & (style < 0.45))
    if tiled.size:
        at, zt, ft = a[tiled], z[tiled], fp[tiled]
        tv = 0.8 + 0.4 * rand2(np.floor(at / 0.6), np.floor(zt / 0.3), seed[tiled] + 69)
        grout = np.maximum(_grid_line(at, 0.6, 0.02, ft), _grid_line(zt, 0.3, 0.02, ft))
        base[tiled] = _mix(base[tiled] * tv[:, None], srgb((90, 90, 88)), grout)
    # stains, sharp-edged damp patches and peeled plaster
    stain = 1 + 0.45 * fbm(a, z * 0.5, fp, 3.0, 4, seed + 62) - 0.25 * (z < 0.6)
    stain *= np.where(vnoise(a / 0.8, z / 0.8, seed + 70) > 0.78, 0.7, 1.0)
    base *= np.clip(stain, 0.3, 1.6)[:, None]
    # windows on the street face above the ground floor
    up = np.flatnonzero(front & (z >= 3.2))
    if up.size:
        au, zu, fu, su = a[up], z[up], fp[up], seed[up]
        ci, cj = np.floor(au / 2.6), np.floor(zu / 3.2)
        fa, fz = au - ci * 2.6, zu - cj * 3.2
        has = rand2(ci, cj, su + 63) > 0.2
        win = has & (fa > 0.55) & (fa < 2.05) & (fz > 0.9) & (fz < 2.4)
        frame = has & (fa > 0.42) & (fa < 2.18) & (fz > 0.78) & (fz < 2.52) & ~win
        ac = has & ~win & ~frame & (rand2(ci, cj, su + 72) > 0.6) & (fa > 0.75) & (fa < 1.55) \
            & (fz > 0.2) & (fz < 0.7)
        wl = lod(1.5, fu)[:, None]
        col = base[up]
        k = np.flatnonzero(win)
        if k.size:
            glass = srgb((40, 50, 60)) * (0.6 + 0.8 * rand2(ci[k], cj[k], su[k] + 64))[:, None]
            glass[rand2(ci[k], cj[k], su[k] + 65) > 0.75] = srgb((120, 115, 100))  # shutters
            bars = (rand2(ci[k], cj[k], su[k] + 71) > 0.5) & (np.mod(fa[k], 0.15) < 0.03)
            glass[bars] += (srgb((60, 60, 60)) - glass[bars]) * lod(0.05, fu[k][bars])[:, None]
            col[k] += (glass - col[k]) * wl[k]
        k = np.flatnonzero(frame)
        col[k] += (srgb((215, 210, 200)) - col[k]) * wl[k]
        k = np.flatnonzero(ac)  # outdoor AC units and meter boxes
        col[k] = srgb((215, 215, 210)) * (0.85 + 0.3 * _grid_line(fz[k], 0.06, 0.015, fu[k]))[:, None]
        base[up] = col
    # shop fronts on the ground floor: rolling shutters or an open, dark shop
    low = np.flatnonzero(front & (z < 2.6))
    if low.size:
        cell = np.floor(a[low] / 4.0)
        shop = low[rand2(cell, 0, seed[low] + 66) > 0.35]
        if shop.size:
            zs, fs = z[shop], fp[shop]
            open_ = rand2(np.floor(a[shop] / 4.0), 1, seed[shop] + 67) > 0.5
            sh = srgb((140, 140, 135)) * (0.75 + 0.5 * _grid_line(zs, 0.09, 0.03, fs))[:, None]
            inside = srgb((35, 30, 28)) * (1 + 1.5 * fbm(a[shop], zs, fs, 0.6, 3, 68))[:, None]
            base[shop] = np.where(open_[:, None], inside, sh)
    base[np.abs(h.nl[:, 2]) > 0.7] = srgb((110, 108, 105))  # roofs
    return np.clip(base, 0, 1)


def wall(h: Hits) -> np.ndarray:
    a, z, _ = _facade_coords(h)
    fp, seed = h.fp, h.seed
    col = h.colour * (1 + 0.5 * fbm(a, z, fp, 2.5, 5, seed + 71))[:, None]
    col *= (1 - 0.35 * np.clip(0.5 - z, 0, 0.5) * 2)[:, None]
    # posters and painted advertisements
    pi, pj = np.floor(a / 1.4), np.floor((z - 0.3) / 1.1)
    poster = (rand2(pi, pj, seed + 72) > 0.72) & (pj == 0) & (np.mod(a, 1.4) > 0.2)
    pc = srgb((230, 60, 40)) * rand2(pi, pj, seed + 73)[:, None] + srgb((30, 40, 200)) * rand2(
        pi, pj, seed + 74)[:, None]
    text = _grid_line(z, 0.12, 0.05, fp) * (rand2(np.floor(a / 0.1), np.floor(z / 0.12), seed + 75) > 0.4)
    pc = _mix(pc, np.ones(3, np.float32) * 0.9, text * 0.8)
    return np.where(poster[:, None], pc, np.clip(col, 0, 1))


def signboard(h: Hits) -> np.ndarray:
    a, z, front = _facade_coords(h)
    fp, seed = h.fp, h.seed
    bg = h.colour
    ink = h.colour2
    gi, gj = np.floor(a / 0.2), np.floor((z - 0.12) / 0.3)
    ga, gz = np.mod(a, 0.2) / 0.2, np.mod(z - 0.12, 0.3) / 0.3
    glyph = (rand2(gi, gj, seed) > 0.35) & (gz > 0.15) & (gz < 0.85)
    # strokes inside a glyph cell: vertical and horizontal bars chosen by hash
    r = hash2(gi, gj, seed + 1)
    vert = ((r & 3) != 0) & (np.abs(ga - 0.5) < 0.14)
    hor = (((r >> np.uint32(2)) & 3) != 0) & (np.abs(gz - np.where(r & 16, 0.25, 0.75)) < 0.1)
    stroke = glyph & (vert | hor) & front
    w = lod(0.06, fp)
    col = _mix(bg, ink, stroke * w + (1 - w) * 0.25 * front)
    border = (np.mod(z, 0.8) < 0.05) | (np.mod(z, 0.8) > 0.75)
    return _mix(col, srgb((240, 240, 240)), border * lod(0.05, fp) * front)


def pole(h: Hits) -> np.ndarray:
    z, fp = h.pl[:, 2], h.fp
    u, _ = planar(h)
    col = srgb((150, 148, 142)) * (1 + 0.5 * fbm(u * 3, z, fp, 0.8, 3, h.seed + 81))[:, None]
    banded = rand2(h.seed, 0, 82) > 0.5
    band = banded & (z < 1.5) & (np.mod(z, 0.5) < 0.25)
    col[band] = srgb((25, 25, 25))
    poster = (z > 1.6) & (z < 2.3) & (rand2(h.seed, 1, 83) > 0.5)
    return np.where(poster[:, None], h.colour2, col)


def bark(h: Hits) -> np.ndarray:
    u, v = planar(h)
    col = srgb((85, 65, 45)) * (1 + 0.9 * fbm(u * 6, v * 0.8, h.fp, 0.6, 3, h.seed + 91))[:, None]
    white = h.pl[:, 2] < 1.0  # trunks painted white at the bottom, as along Indian roads
    return np.where((white & (rand2(h.seed, 0, 92) > 0.5))[:, None], srgb((220, 215, 205)), col)


def leaves(h: Hits) -> np.ndarray:
    p, fp = h.pl, h.fp
    n1 = fbm(p[:, 0] + 0.7 * p[:, 2], p[:, 1] - 0.5 * p[:, 2], fp, 1.2, 4, h.seed + 101)
    clumps = vnoise(p[:, 0] / 0.35 + p[:, 2], p[:, 1] / 0.35 - p[:, 2], h.seed + 102)
    shade = 0.55 + 0.9 * n1 + 0.6 * (clumps - 0.5) * lod(0.35, fp)
    return h.colour * np.clip(shade, 0.15, 1.8)[:, None]


def body(h: Hits) -> np.ndarray:
    p, fp = h.pl, h.fp
    n = np.abs(h.nl)
    col = h.colour * (1 + 0.12 * fbm(p[:, 0], p[:, 2], fp, 1.0, 3, h.seed + 111))[:, None]
    end = (n[:, 0] > n[:, 1]) & (n[:, 0] > n[:, 2])  # front / rear faces
    rear = end & (p[:, 0] < 0)
    front = end & (p[:, 0] > 0)
    ay = np.abs(p[:, 1])
    plate = end & (ay < 0.25) & (p[:, 2] > 0.42) & (p[:, 2] < 0.58)
    chars = (rand2(np.floor(p[:, 1] / 0.05), 0, h.seed + 112) > 0.45) & (np.abs(p[:, 2] - 0.5) < 0.05)
    plate_col = np.where(rear[:, None] & (rand2(h.seed, 0, 113) > 0.5)[:, None],
                         srgb((235, 200, 40)), srgb((240, 240, 240)))
    plate_col = _mix(plate_col, np.zeros(3, np.float32), chars * lod(0.05, fp))
    lamp = end & (ay > 0.5) & (ay < 0.8) & (p[:, 2] > 0.7) & (p[:, 2] < 0.9)
    lamp_col = np.where(rear[:, None], srgb((180, 20, 20)), srgb((235, 235, 220)))
    side = (n[:, 1] >= n[:, 0]) & (n[:, 1] >= n[:, 2])
    seam = side & (np.abs(np.mod(p[:, 0] + 0.2, 1.15) - 0.575) > 0.555)
    col = _mix(col, col * 0.35, seam * lod(0.05, fp))
    col = np.where(lamp[:, None], lamp_col, col)
    col = np.where(plate[:, None], plate_col, col)
    grille = front & (ay < 0.45) & (p[:, 2] > 0.62) & (p[:, 2] < 0.8)
    return np.where(grille[:, None], srgb((30, 30, 32)), col)


def cabin(h: Hits) -> np.ndarray:
    p, fp = h.pl, h.fp
    roof = np.abs(h.nl[:, 2]) > 0.6
    glass = srgb((30, 38, 48)) * (0.8 + 0.6 * np.clip((p[:, 2] - 1.0) * 2, 0, 1))[:, None]
    glass = glass * (1 + 0.6 * fbm(p[:, 0] + p[:, 1], p[:, 2], fp, 0.8, 2, h.seed + 121))[:, None]
    pillar = (np.abs(h.nl[:, 1]) > 0.5) & (np.abs(p[:, 0] + 0.35) < 0.07)
    return np.where((roof | pillar)[:, None], h.colour, glass)


def tyre(h: Hits) -> np.ndarray:
    hub = (np.abs(h.nl[:, 1]) > 0.8)
    u, v = h.pl[:, 0], h.pl[:, 2]
    col = _grey(0.03 + 0.02 * fbm(u, v, h.fp, 0.2, 2, 131))
    rim = hub & (rand2(np.floor(u * 12), np.floor(v * 12), h.seed + 132) > 0.6)
    return np.where(rim[:, None], srgb((120, 120, 125)) * 0.6, col)


def canopy(h: Hits) -> np.ndarray:
    p = h.pl
    col = h.colour2 * (1 + 0.3 * fbm(p[:, 0], p[:, 1] + p[:, 2], h.fp, 0.5, 3, h.seed + 141))[:, None]
    stitch = _grid_line(p[:, 0], 0.5, 0.02, h.fp) * (np.abs(h.nl[:, 2]) > 0.6)
    return _mix(col, col * 0.4, stitch)


def skin(h: Hits) -> np.ndarray:
    tone = srgb((120, 80, 55)) * (0.7 + 0.6 * rand2(h.seed, 0, 151))[:, None]
    hair = h.nl[:, 2] > 0.55  # the top of the head
    return np.where(hair[:, None], srgb((20, 18, 16)), tone)


def shirt(h: Hits) -> np.ndarray:
    p, fp = h.pl, h.fp
    pattern = rand2(h.seed, 0, 161)
    stripes = (pattern < 0.35) & (np.mod(p[:, 2], 0.12) < 0.05)
    checks = (pattern > 0.8) & ((np.mod(p[:, 2], 0.1) < 0.05) ^ (np.mod(p[:, 0] + p[:, 1], 0.1) < 0.05))
    col = h.colour * (1 + 0.15 * fbm(p[:, 0] + p[:, 1], p[:, 2], fp, 0.3, 2, h.seed + 162))[:, None]
    alt = col * 0.45 + 0.25
    return _mix(col, alt, (stripes | checks) * lod(0.05, fp))


def trousers(h: Hits) -> np.ndarray:
    return h.colour2 * (1 + 0.2 * fbm(h.pl[:, 0] + h.pl[:, 1], h.pl[:, 2], h.fp, 0.3, 2,
                                      h.seed + 171))[:, None]


def helmet(h: Hits) -> np.ndarray:
    visor = (h.pl[:, 0] > -0.02) & (np.abs(h.pl[:, 2] - 1.63) < 0.05)
    return np.where(visor[:, None], srgb((20, 20, 25)), h.colour2)


def metal(h: Hits) -> np.ndarray:
    u, v = planar(h)
    return _grey(0.12 + 0.05 * fbm(u, v, h.fp, 0.5, 2, 181))


def bus(h: Hits) -> np.ndarray:
    p, fp = h.pl, h.fp
    n = np.abs(h.nl)
    col = body(h)
    side = (n[:, 1] >= n[:, 0]) & (n[:, 1] >= n[:, 2])
    band = side & (p[:, 2] > 1.05) & (p[:, 2] < 1.3)
    col = np.where(band[:, None], h.colour2, col)
    win = side & (p[:, 2] > 1.6) & (p[:, 2] < 2.6) & (np.mod(p[:, 0], 1.2) > 0.12)
    glass = srgb((30, 40, 50)) * (1 + 0.5 * fbm(p[:, 0], p[:, 2], fp, 0.8, 2, 191))[:, None]
    col = np.where(win[:, None], glass, col)
    end = (n[:, 0] > n[:, 1]) & (n[:, 0] > n[:, 2])
    screen = end & (p[:, 2] > 1.5) & (p[:, 2] < 2.65) & (np.abs(p[:, 1]) < 1.1)
    board = end & (p[:, 2] > 2.7) & (p[:, 2] < 2.95) & (np.abs(p[:, 1]) < 0.9)
    led = (rand2(np.floor(p[:, 1] / 0.08), np.floor(p[:, 2] / 0.08), h.seed + 192) > 0.5)
    col = np.where(screen[:, None], glass, col)
    return np.where(board[:, None], np.where(led[:, None], srgb((250, 160, 20)), srgb((10, 10, 10))), col)


def cargo(h: Hits) -> np.ndarray:
    fp = h.fp
    u, v = planar(h)
    band = np.floor(v / 0.45)
    c1, c2 = h.colour, h.colour2
    col = np.where((np.mod(band, 2) == 0)[:, None], c1, c2)
    diamond = (np.abs(np.mod(u, 0.6) - 0.3) + np.abs(np.mod(v, 0.45) - 0.225)) < 0.12
    col = _mix(col, srgb((240, 230, 210)), diamond * lod(0.2, fp))
    return col * (1 + 0.2 * fbm(u, v, fp, 1.0, 3, h.seed + 201))[:, None]


SHADERS = {
    M.ASPHALT: asphalt, M.PAVING: paving, M.KERB: kerb, M.GROUND: ground, M.FACADE: facade,
    M.WALL: wall, M.SIGNBOARD: signboard, M.POLE: pole, M.BARK: bark, M.LEAVES: leaves,
    M.BODY: body, M.CABIN: cabin, M.TYRE: tyre, M.CANOPY: canopy, M.SKIN: skin, M.SHIRT: shirt,
    M.TROUSERS: trousers, M.HELMET: helmet, M.METAL: metal, M.BUS: bus, M.CARGO: cargo,
}


def sky(dirs: np.ndarray, fp_rad: float) -> np.ndarray:
    """Sky colour for unit ray directions (N, 3) (world, z up): horizon-to-zenith
    gradient with soft clouds on a plane 1.5 km up (features at infinity)."""
    e = np.clip(dirs[:, 2], -1.0, 1.0)
    t = np.sqrt(np.clip(e, 0.0, 1.0))[:, None]
    col = srgb((205, 215, 225)) * (1 - t) + srgb((95, 145, 210)) * t
    up = e > 0.03
    if up.any():
        k = 1500.0 / e[up]
        u, v = dirs[up, 0] * k, dirs[up, 1] * k
        fp = np.full(u.shape, 1500.0 * fp_rad, np.float32) / e[up] ** 2
        c = fbm(u, v, fp, 900.0, 4, 211)
        cloud = np.clip((c + 0.05) * 2.5, 0, 1) * np.clip((e[up] - 0.03) * 8, 0, 1)
        col[up] = _mix(col[up], srgb((240, 240, 240)), cloud)
    return col
