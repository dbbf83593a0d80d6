"""The road: a centreline of straights, gentle curves and sharp turns, plus its layout.

The centreline is sampled every :data:`DS` metres of arc length ``s``. Road
coordinates are ``(s, d)``: ``d`` is the signed lateral offset in metres, positive
to the left of the direction of increasing ``s`` (traffic keeps left; the ego vehicle
drives towards increasing ``s``). The road surface is the plane ``z = 0``.

Besides the geometry the road carries its layout along ``s``: width, where each side
has a raised footpath, where (faded) markings are painted.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from pipelines.sources.synthetic.config import WorldConfig

log = logging.getLogger(__name__)

DS = 0.5  # centreline sampling step, metres
EGO_START_S = 60.0  # arc length where the ego vehicle starts (road exists behind it)
VIEW_AHEAD_M = 220.0  # road built beyond the farthest point the ego vehicle can reach


@dataclass
class Intervals:
    """Sorted, disjoint ``[start, end)`` intervals of arc length with one value each."""

    start: np.ndarray
    end: np.ndarray
    value: np.ndarray

    def lookup(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(inside, value)`` at arc lengths ``s``; value is 0 outside."""
        s = np.asarray(s, dtype=np.float64)
        i = np.searchsorted(self.start, s, side="right") - 1
        ok = i >= 0
        ic = np.clip(i, 0, max(len(self.start) - 1, 0))
        if len(self.start) == 0:
            return np.zeros(s.shape, bool), np.zeros(s.shape)
        inside = ok & (s < self.end[ic])
        return inside, np.where(inside, self.value[ic], 0.0)


def _random_intervals(rng: np.random.Generator, length: float, coverage: float,
                      mean_on: float, values: tuple[float, float] = (1.0, 1.0)) -> Intervals:
    """Alternating on/off stretches whose long-run on-fraction is ``coverage``."""
    if coverage <= 0:
        return Intervals(np.zeros(0), np.zeros(0), np.zeros(0))
    mean_off = mean_on * (1 - coverage) / coverage
    starts, ends, vals = [], [], []
    s = -rng.uniform(0, mean_on)
    on = True
    while s < length:
        span = rng.exponential(mean_on if on else mean_off) + (5.0 if on else 0.0)
        if on:
            starts.append(s)
            ends.append(s + span)
            vals.append(rng.uniform(*values))
        s += span
        on = not on if mean_off > 0 else True
    return Intervals(np.array(starts), np.array(ends), np.array(vals))


@dataclass
class Road:
    """Sampled centreline and layout. Arrays are (M,) over ``s = 0, DS, 2 DS, ...``."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # rad, unwrapped, direction of increasing s
    curvature: np.ndarray  # 1/m, positive = turning left
    width: np.ndarray  # kerb to kerb, metres
    footpath_left: Intervals
    footpath_right: Intervals
    markings: Intervals  # value = paint opacity in (0, 1)
    sharp_turn_s: np.ndarray  # arc length at the middle of each sharp turn

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def _interp(self, arr: np.ndarray, s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, arr)

    def width_at(self, s: np.ndarray) -> np.ndarray:
        return self._interp(self.width, s)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return self._interp(self.heading, s)

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        return self._interp(self.curvature, s)

    def to_world(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``(x, y)`` of road coordinates ``(s, d)`` (arrays broadcast)."""
        s = np.asarray(s, dtype=np.float64)
        h = self.heading_at(s)
        cx, cy = self._interp(self.x, s), self._interp(self.y, s)
        return cx - np.asarray(d) * np.sin(h), cy + np.asarray(d) * np.cos(h)

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates ``(s, d)`` of world points and their distance to the centreline.

        Nearest centreline sample, refined on the adjacent segment; exact to well below
        a centimetre for points within a few tens of metres of the road.
        """
        from scipy.spatial import cKDTree

        if not hasattr(self, "_tree"):
            self._tree = cKDTree(np.stack([self.x, self.y], axis=1))
        pts = np.stack([np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()], 1)
        dist, i = self._tree.query(pts)
        h = self.heading[i]
        tx, ty = np.cos(h), np.sin(h)
        rx, ry = pts[:, 0] - self.x[i], pts[:, 1] - self.y[i]
        s = np.clip(self.s[i] + rx * tx + ry * ty, 0.0, self.length)
        d = -rx * ty + ry * tx
        shape = np.shape(x)
        return s.reshape(shape), d.reshape(shape), dist.reshape(shape)

    def clearance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance of world points to the nearest kerb, metres (negative on the road)."""
        s, d, dist = self.project(x, y)
        return dist - self.width_at(s) / 2.0


def build_road(cfg: WorldConfig, rng: np.random.Generator) -> Road:
    """Generate a road long enough for the whole drive plus the view ahead.

    Sharp turns (60-110 deg, radius 9-14 m) are spread over the stretch the ego vehicle
    is expected to drive; elsewhere straights alternate with gentle curves. The heading
    stays within +-100 deg of the initial direction, and a road that would come back
    close to itself is regenerated.
    """
    reach = cfg.duration_s * cfg.max_speed_mps
    length = EGO_START_S + reach + VIEW_AHEAD_M
    expected = max(cfg.duration_s * cfg.cruise_speed_mps * 0.5, 1.0)
    for attempt in range(30):
        road = _try_build(cfg, rng, length, expected, sharp=cfg.sharp_turns if attempt < 20 else 0)
        if _self_clear(road, cfg):
            return road
        log.debug("road attempt %d came back close to itself; regenerating", attempt)
    return road  # the last attempt has no sharp turns; gentle curves cannot fold back


def _try_build(cfg: WorldConfig, rng: np.random.Generator, length: float, expected: float,
               sharp: int) -> Road:
    heading0 = rng.uniform(-math.pi, math.pi)
    # sharp turn positions along the driven stretch, at least 45 m apart
    lo, hi = EGO_START_S + 25.0, EGO_START_S + max(expected, 30.0)
    turns: list[float] = []
    for _ in range(sharp * 20):
        if len(turns) >= sharp:
            break
        c = rng.uniform(lo, hi)
        if all(abs(c - t) > 45.0 for t in turns):
            turns.append(c)
    turns.sort()

    # piecewise-constant curvature profile (segments of arc length)
    seg_len: list[float] = []
    seg_k: list[float] = []
    seg_sharp: list[bool] = []
    s, rel = 0.0, 0.0  # rel: heading relative to heading0

    def pick_sign(angle: float) -> float:
        ok = [sg for sg in (-1.0, 1.0) if abs(rel + sg * angle) <= math.radians(100)]
        if not ok:
            return -math.copysign(1.0, rel)
        return float(ok[int(rng.integers(len(ok)))])

    ti = 0
    while s < length:
        if ti < len(turns) and s + 30.0 >= turns[ti] - 15.0:
            # straight up to the sharp turn, then the turn centred on turns[ti]
            radius = rng.uniform(9.0, 14.0)
            angle = math.radians(rng.uniform(60.0, 110.0))
            sign = pick_sign(angle)
            arc = radius * angle
            pre = max(turns[ti] - arc / 2 - s, 0.0)
            if pre > 0:
                seg_len.append(pre)
                seg_k.append(0.0)
                seg_sharp.append(False)
            seg_len.append(arc)
            seg_k.append(sign / radius)
            seg_sharp.append(True)
            s += pre + arc
            rel += sign * angle
            ti += 1
            continue
        if rng.uniform() < 0.5:
            span = rng.uniform(15.0, 70.0)
            k = 0.0
        else:
            radius = rng.uniform(40.0, 200.0)
            angle = math.radians(rng.uniform(5.0, 35.0))
            span = radius * angle
            k = pick_sign(angle) / radius
        if ti < len(turns):
            span = min(span, max(turns[ti] - 45.0 - s, 1.0))
        rel += span * k
        seg_len.append(span)
        seg_k.append(k)
        seg_sharp.append(False)
        s += span

    n = int(math.ceil(length / DS)) + 1
    ss = np.arange(n) * DS
    ends = np.cumsum(seg_len)
    idx = np.minimum(np.searchsorted(ends, ss, side="right"), len(seg_len) - 1)
    kappa = np.asarray(seg_k)[idx]
    # ease curvature over ~4 m so the heading is smooth (clothoid-like transitions)
    win = int(4.0 / DS) | 1
    kern = np.ones(win) / win
    kappa_s = np.convolve(np.pad(kappa, win // 2, mode="edge"), kern, mode="valid")
    heading = heading0 + np.concatenate([[0.0], np.cumsum((kappa_s[:-1] + kappa_s[1:]) / 2 * DS)])
    mid = (heading[:-1] + heading[1:]) / 2
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * DS)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * DS)])

    # width: smooth variation of +-15 %, a little wider in sharp turns
    width = np.full(n, cfg.road_width_m)
    for period in (rng.uniform(70, 120), rng.uniform(150, 260)):
        width *= 1.0 + 0.075 * np.sin(2 * math.pi * ss / period + rng.uniform(0, 2 * math.pi))
    width *= 1.0 + 0.15 * np.clip(np.abs(kappa_s) * 9.0, 0, 1)

    fp_cov = cfg.footpath_coverage
    return Road(
        s=ss, x=x, y=y, heading=heading, curvature=kappa_s, width=width,
        footpath_left=_random_intervals(rng, length, fp_cov, 90.0),
        footpath_right=_random_intervals(rng, length, fp_cov, 90.0),
        markings=_random_intervals(rng, length, cfg.marking_coverage, 60.0, (0.25, 0.8)),
        sharp_turn_s=np.array(
            [e - L / 2 for e, L, sh in zip(ends, seg_len, seg_sharp, strict=True) if sh]
        ),
    )


def _self_clear(road: Road, cfg: WorldConfig) -> bool:
    """True if no two parts of the road more than 80 m apart along it come within
    the width of two roads with footpaths and a row of buildings."""
    step = 8
    pts = np.stack([road.x[::step], road.y[::step]], 1)
    ss = road.s[::step]
    need = float(road.width.max()) + 2 * cfg.footpath_width_m + 30.0
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    far_along = np.abs(ss[:, None] - ss[None, :]) > 80.0
    return not bool(np.any((d2 < need * need) & far_along))
