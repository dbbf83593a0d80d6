"""Traffic: composite agent meshes and their motion.

Templates are built in the agent's local frame (x forward, y left, z up, origin on the
ground at the centre of the footprint) from several parts, so silhouettes are not
convex: body + tapered cabin + wheels with ground clearance; an open auto-rickshaw;
a rider on the two-wheeler; pedestrians with two legs, arms, torso and head. Legs and
arms swing (animation groups rotate about the hip / shoulder).

Motion is generated in road coordinates ``(s, d)`` on the IMU tick grid and stored in
world coordinates; :meth:`Traffic.states_at` interpolates any time. Paths are drawn
with rejection sampling so no agent ever overlaps the ego vehicle's footprint and
moving agents do not overlap each other: vehicles weave and change their lateral
position (no lanes), oncoming traffic keeps to the right half, some vehicles overtake
and cut in front of the ego vehicle, pedestrians walk, stand, or cross anywhere.
The agents the ego vehicle reacts to (:mod:`~pipelines.sources.synthetic.causes`) come
first, on the paths the ego's drive planned for them; the rest are drawn around them.
With ``WorldConfig.reactive_traffic`` (the default) moving vehicles react too: they
slow for bends, follow slower traffic, and stop behind standing vehicles and for
pedestrians in their way (:mod:`~pipelines.sources.synthetic.reactions`), and each
frame records why (``Agent.reaction``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

import pipelines.sources.synthetic.meshes as mh
from pipelines.contracts.classes import CLASS_ID
from pipelines.sources.synthetic.causes import CauseTrack
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.ego import (
    A_LAT,
    EGO_HALF_WIDTH,
    EGO_LENGTH_FRONT,
    EGO_LENGTH_REAR,
    EgoTrack,
)
from pipelines.sources.synthetic.reactions import (
    Obstacles,
    bend_caps,
    coarse_index,
    drive,
    stack_obstacles,
)
from pipelines.sources.synthetic.road import Road
from pipelines.sources.synthetic.textures import M, srgb

log = logging.getLogger(__name__)

VEH = CLASS_ID["vehicle"]
TWO = CLASS_ID["two_wheeler"]
PED = CLASS_ID["pedestrian"]

# animation groups of template vertices
G_LEG_L, G_LEG_R, G_ARM_L, G_ARM_R = 1, 2, 3, 4


@dataclass
class Template:
    """An agent's mesh in its local frame and its box size (l, w, h) in metres."""

    kind: str
    klass: int
    mesh: mh.Mesh
    size: tuple[float, float, float]
    hip_z: float = 0.0
    shoulder_z: float = 0.0


def _wheels(xs: list[float], ys: list[float], r: float, w: float) -> list[mh.Mesh]:
    return [mh.cylinder((x, y, r), r, w, "y", M.TYRE, VEH, segments=10) for x in xs for y in ys]


def car_template() -> Template:
    parts = [
        mh.frustum(-2.1, 2.1, -0.87, 0.87, 0.32, 1.0, M.BODY, VEH, (0.0, 0.15, 0.03, 0.03)),
        mh.frustum(-1.45, 0.75, -0.8, 0.8, 1.0, 1.5, M.CABIN, VEH, (0.25, 0.45, 0.12, 0.12)),
        *_wheels([-1.35, 1.3], [-0.76, 0.76], 0.32, 0.22),
    ]
    return Template("car", VEH, mh.merge(parts), (4.2, 1.75, 1.5))


def auto_template() -> Template:
    c = M.BODY
    parts = [
        mh.frustum(-1.2, 0.95, -0.66, 0.66, 0.25, 0.72, c, VEH),  # passenger tub
        mh.frustum(0.95, 1.35, -0.42, 0.42, 0.25, 1.05, c, VEH, (0.0, 0.12, 0.06, 0.06)),  # nose
        mh.box((1.0, 0.0, 1.32), (0.06, 1.15, 0.55), M.CABIN, VEH),  # windscreen
        mh.box((1.0, 0.6, 1.2), (0.06, 0.06, 0.9), M.METAL, VEH),  # posts
        mh.box((1.0, -0.6, 1.2), (0.06, 0.06, 0.9), M.METAL, VEH),
        mh.frustum(-1.25, 1.05, -0.68, 0.68, 1.62, 1.78, M.CANOPY, VEH, (0.1, 0.05, 0.05, 0.05)),
        mh.box((-1.18, 0.0, 1.18), (0.1, 1.3, 0.9), M.CANOPY, VEH),  # rear panel
        mh.cylinder((1.1, 0.0, 0.22), 0.22, 0.12, "y", M.TYRE, VEH, segments=10),
        *_wheels([-0.8], [-0.6, 0.6], 0.22, 0.14),
    ]
    return Template("auto", VEH, mh.merge(parts), (2.7, 1.36, 1.78))


def bus_template() -> Template:
    parts = [
        mh.frustum(-5.5, 5.5, -1.25, 1.25, 0.45, 3.05, M.BUS, VEH, (0.0, 0.12, 0.02, 0.02)),
        mh.box((-1.0, 0.0, 3.15), (3.0, 1.6, 0.22), M.METAL, VEH),  # roof unit
        *_wheels([-3.4, 3.6], [-1.05, 1.05], 0.5, 0.3),
    ]
    return Template("bus", VEH, mh.merge(parts), (11.0, 2.5, 3.26))


def truck_template() -> Template:
    parts = [
        mh.frustum(2.3, 4.0, -1.2, 1.2, 0.7, 2.9, M.BODY, VEH, (0.0, 0.35, 0.05, 0.05)),  # cab
        mh.frustum(-4.0, 2.1, -1.24, 1.24, 1.0, 3.3, M.CARGO, VEH),  # cargo box
        mh.box((-0.9, 0.0, 0.85), (6.2, 1.0, 0.3), M.METAL, VEH),  # chassis
        *_wheels([-2.9, -1.8, 2.9], [-1.0, 1.0], 0.5, 0.3),
    ]
    return Template("truck", VEH, mh.merge(parts), (8.0, 2.48, 3.3))


def two_wheeler_template() -> Template:
    t = TWO
    parts = [
        mh.cylinder((0.65, 0.0, 0.3), 0.3, 0.1, "y", M.TYRE, t, segments=12),
        mh.cylinder((-0.62, 0.0, 0.3), 0.3, 0.12, "y", M.TYRE, t, segments=12),
        mh.frustum(-0.75, 0.45, -0.16, 0.16, 0.38, 0.78, M.BODY, t, (0.1, 0.1, 0.02, 0.02)),
        mh.box((0.55, 0.0, 0.72), (0.1, 0.12, 0.62), M.METAL, t),  # fork
        mh.box((0.5, 0.0, 1.05), (0.06, 0.72, 0.05), M.METAL, t),  # handlebar
        mh.box((0.62, 0.0, 0.95), (0.2, 0.32, 0.22), M.BODY, t),  # headlamp cowl
        # rider: torso, head with helmet, thighs, shins, arms
        mh.frustum(-0.35, -0.05, -0.21, 0.21, 0.85, 1.48, M.SHIRT, t, (0.12, -0.05, 0.02, 0.02)),
        mh.sphere((-0.12, 0.0, 1.63), 0.14, M.HELMET, t),
        mh.box((-0.05, 0.14, 0.88), (0.45, 0.14, 0.14), M.TROUSERS, t),
        mh.box((-0.05, -0.14, 0.88), (0.45, 0.14, 0.14), M.TROUSERS, t),
        mh.box((0.18, 0.17, 0.62), (0.12, 0.11, 0.45), M.TROUSERS, t),
        mh.box((0.18, -0.17, 0.62), (0.12, 0.11, 0.45), M.TROUSERS, t),
        mh.box((0.2, 0.26, 1.25), (0.55, 0.08, 0.08), M.SHIRT, t),
        mh.box((0.2, -0.26, 1.25), (0.55, 0.08, 0.08), M.SHIRT, t),
    ]
    return Template("two_wheeler", TWO, mh.merge(parts), (1.9, 0.74, 1.77))


def pedestrian_template(scale: float = 1.0) -> Template:
    p = PED
    s = scale
    parts = [
        mh.box((0.0, 0.1 * s, 0.43 * s), (0.15 * s, 0.14 * s, 0.86 * s), M.TROUSERS, p, G_LEG_L),
        mh.box((0.0, -0.1 * s, 0.43 * s), (0.15 * s, 0.14 * s, 0.86 * s), M.TROUSERS, p, G_LEG_R),
        mh.frustum(-0.12 * s, 0.12 * s, -0.2 * s, 0.2 * s, 0.84 * s, 1.45 * s, M.SHIRT, p,
                   (0.0, 0.0, -0.02 * s, -0.02 * s)),
        mh.sphere((0.0, 0.0, 1.57 * s), (0.1 * s, 0.09 * s, 0.115 * s), M.SKIN, p),
        mh.box((0.0, 0.28 * s, 1.12 * s), (0.09 * s, 0.08 * s, 0.6 * s), M.SHIRT, p, G_ARM_L),
        mh.box((0.0, -0.28 * s, 1.12 * s), (0.09 * s, 0.08 * s, 0.6 * s), M.SHIRT, p, G_ARM_R),
    ]
    return Template("pedestrian", PED, mh.merge(parts), (0.3 * s, 0.64 * s, 1.69 * s),
                    hip_z=0.86 * s, shoulder_z=1.42 * s)


# --- colours --------------------------------------------------------------------

_PAINT = {
    "car": [(235, 235, 232), (190, 192, 196), (120, 122, 126), (25, 25, 28), (160, 20, 25),
            (30, 60, 140), (110, 25, 35), (230, 230, 225), (200, 200, 205)],
    "auto": [(20, 110, 45), (25, 120, 50), (200, 160, 20)],
    "bus": [(170, 30, 30), (40, 80, 160), (30, 120, 60), (215, 215, 210)],
    "truck": [(210, 120, 20), (230, 190, 30), (40, 90, 170), (170, 40, 40)],
    "two_wheeler": [(20, 20, 22), (150, 20, 25), (30, 50, 130), (130, 132, 136), (235, 235, 235)],
    "pedestrian": [(200, 40, 40), (40, 90, 170), (230, 200, 60), (240, 240, 235), (60, 140, 80),
                   (150, 60, 140), (230, 120, 40), (90, 90, 95)],
}
_SECOND = {
    "auto": [(230, 190, 20), (25, 25, 25)],
    "bus": [(230, 230, 225), (240, 190, 30)],
    "truck": [(30, 120, 60), (190, 30, 40), (230, 230, 230)],
    "two_wheeler": [(200, 30, 30), (240, 240, 240), (25, 25, 25), (240, 200, 30)],
    "pedestrian": [(30, 35, 60), (40, 40, 42), (150, 130, 95), (70, 70, 80)],
    "car": [(30, 30, 30)],
}


@dataclass
class Agent:
    """One agent. Track arrays are (K+1,) on the ego's IMU tick grid."""

    id: int
    kind: str
    template: Template
    colour: np.ndarray  # (3,) linear RGB
    colour2: np.ndarray  # (3,) secondary colour (canopy, trousers, helmet, livery)
    seed: int
    parked: bool
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    phase: np.ndarray  # walk-cycle phase, rad
    active: np.ndarray  # bool: on the built stretch of road
    event: int = -1  # index into EgoTrack.causes when this agent is the cause of an ego event
    reaction: np.ndarray | None = None  # (K+1,) int8 reactions.REACTIONS ids; None: not reactive

    @property
    def klass(self) -> int:
        return self.template.klass


@dataclass
class AgentState:
    """States of all agents at one time: (A,) arrays."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    phase: np.ndarray
    active: np.ndarray


class Traffic:
    """All agents of a world with their tracks on the tick grid."""

    def __init__(self, agents: list[Agent], t0_ns: int, dt_ns: int):
        self.agents = agents
        self.t0_ns, self.dt_ns = t0_ns, dt_ns
        if agents:
            self._x = np.stack([a.x for a in agents])
            self._y = np.stack([a.y for a in agents])
            self._yaw = np.stack([np.unwrap(a.yaw) for a in agents])
            self._ph = np.stack([a.phase for a in agents])
            self._act = np.stack([a.active for a in agents])

    def __len__(self) -> int:
        return len(self.agents)

    def states_at(self, t_ns: int) -> AgentState:
        """Linear interpolation of every agent's track at time ``t_ns``."""
        if not self.agents:
            z = np.zeros(0)
            return AgentState(z, z, z, z, np.zeros(0, bool))
        f = (int(t_ns) - self.t0_ns) / self.dt_ns
        n = self._x.shape[1]
        k = int(min(max(math.floor(f), 0), n - 2))
        w = min(max(f - k, 0.0), 1.0)

        def lerp(a: np.ndarray) -> np.ndarray:
            return a[:, k] * (1 - w) + a[:, k + 1] * w

        return AgentState(lerp(self._x), lerp(self._y), lerp(self._yaw), lerp(self._ph),
                          self._act[:, k] & self._act[:, k + 1])


# --- motion ------------------------------------------------------------------------


def _smooth_profile(rng: np.random.Generator, t: np.ndarray, lo: float, hi: float,
                    knot_s: tuple[float, float], p_zero: float = 0.0) -> np.ndarray:
    """Random positive signal over times ``t`` (s): knots every knot_s seconds with values
    in [lo, hi] (or 0 with probability p_zero), linearly joined and smoothed over 2 s."""
    t_end = float(t[-1]) + 1.0
    kt = [float(t[0]) - 1.0]
    while kt[-1] < t_end:
        kt.append(kt[-1] + rng.uniform(*knot_s))
    kv = np.where(rng.uniform(size=len(kt)) < p_zero, 0.0, rng.uniform(lo, hi, len(kt)))
    v = np.interp(t, kt, kv)
    dt = float(t[1] - t[0])
    win = max(int(2.0 / dt) | 1, 1)
    return np.convolve(np.pad(v, win // 2, mode="edge"), np.ones(win) / win, mode="valid")


def _integrate(v: np.ndarray, t: np.ndarray, anchor: int, s_anchor: float,
               direction: float) -> np.ndarray:
    """s(t) with s(t[anchor]) = s_anchor and ds/dt = direction * v (trapezoid)."""
    dt = np.diff(t)
    cum = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)])
    return s_anchor + direction * (cum - cum[anchor])


def _weave(rng: np.random.Generator, t: np.ndarray, amp: float, lane_changes: float) -> np.ndarray:
    """Lateral wander (m): two sinusoids plus occasional smooth lateral steps."""
    d = amp * np.sin(2 * math.pi * t / rng.uniform(5, 12) + rng.uniform(0, 2 * math.pi))
    d += 0.4 * amp * np.sin(2 * math.pi * t / rng.uniform(2, 4) + rng.uniform(0, 2 * math.pi))
    n = rng.poisson(lane_changes * (t[-1] - t[0]) / 10.0)
    for _ in range(int(n)):
        tc, size = rng.uniform(t[0], t[-1]), rng.uniform(-2.0, 2.0)
        d += size * 0.5 * (1 + np.tanh((t - tc) / 0.8))
    return d


@dataclass
class _Path:
    """A candidate path in road coordinates on the tick grid."""

    s: np.ndarray
    d: np.ndarray
    heading_sign: float  # +1 moves/faces towards increasing s, -1 the other way
    half_l: float
    half_w: float
    yaw_rel: np.ndarray | None = None  # yaw relative to the road (overrides motion yaw)
    pedestrian: bool = False
    parked: bool = False  # at the kerb: moving vehicles are drawn clear of it, not stopped by it
    v_des: np.ndarray | None = None  # (K+1,) m/s: the speed a reactive vehicle would like
    reaction: np.ndarray | None = None  # (K+1,) int8: why a reactive vehicle drives as it does


class _Planner:
    """Draws agent paths and checks them against the ego vehicle and each other."""

    def __init__(self, cfg: WorldConfig, road: Road, ego: EgoTrack, rng: np.random.Generator):
        self.cfg, self.road, self.rng = cfg, road, rng
        self.t = (ego.t_ns - ego.t0_ns) * 1e-9
        self.s_e, self.d_e, _ = road.project(ego.x, ego.y)
        self.s_e = np.maximum.accumulate(self.s_e)
        # checking grid: every 5th tick (0.05 s at 100 Hz)
        self.chk = np.arange(0, self.t.shape[0], 5)
        self.taken: list[_Path] = []
        # reactive traffic: the integration grid and the road's bend caps per direction
        self.grid = coarse_index(self.t.shape[0], float(self.t[1] - self.t[0])) if self.t.shape[0] > 1 \
            else np.zeros(1, int)
        self.bend_fwd, self.bend_bwd = bend_caps(road.s, road.curvature, A_LAT)
        self._obstacles: tuple[int, Obstacles] | None = None

    def width(self, s: np.ndarray) -> np.ndarray:
        return self.road.width_at(np.clip(s, 0, self.road.length))

    def free(self, p: _Path, vs_agents: bool = True) -> bool:
        c = self.chk
        s, d = p.s[c], p.d[c]
        # ego footprint: rear axle at s_e, body from -EGO_LENGTH_REAR to +EGO_LENGTH_FRONT
        es = self.s_e[c] + (EGO_LENGTH_FRONT - EGO_LENGTH_REAR) / 2
        ehl = (EGO_LENGTH_FRONT + EGO_LENGTH_REAR) / 2
        hit = (np.abs(s - es) < ehl + p.half_l + 1.5) & (np.abs(d - self.d_e[c]) < EGO_HALF_WIDTH + p.half_w + 0.6)
        if hit.any():
            return False
        if vs_agents:
            for q in self.taken:
                near_s = np.abs(s - q.s[c]) < p.half_l + q.half_l + 0.4
                near_d = np.abs(d - q.d[c]) < p.half_w + q.half_w + 0.3
                if np.any(near_s & near_d):
                    return False
        return True

    def vehicle(self, half_l: float, half_w: float, speed: tuple[float, float],
                weave_amp: float, oncoming: bool) -> _Path:
        rng, t = self.rng, self.t
        a = int(rng.integers(0, t.shape[0]))
        # reactive vehicles stop only for what is ahead of them (reactions.py); the others
        # also stand at random (the same draws either way)
        v = _smooth_profile(rng, t, *speed, knot_s=(3.0, 8.0),
                            p_zero=0.0 if self.cfg.reactive_traffic else 0.08)
        sign = -1.0 if oncoming else 1.0
        ahead = rng.uniform(25.0, 140.0) if oncoming else rng.uniform(-25.0, 80.0)
        s = _integrate(v, t, a, self.s_e[a] + ahead, sign)
        w = self.width(s)
        lim = np.maximum(w / 2 - half_w - 0.25, 0.1)
        if oncoming:
            base = -rng.uniform(0.15, 0.45) * w
        else:
            base = rng.uniform(-0.1, 0.45) * w
        d = np.clip(base + _weave(rng, t, weave_amp, 0.6), -lim, lim)
        return _Path(s, d, sign, half_l, half_w, v_des=v)

    def obstacles(self) -> Obstacles:
        """The ego and every path taken so far, on the integration grid (cached per count)."""
        if self._obstacles is None or self._obstacles[0] != len(self.taken):
            ego = (self.s_e + (EGO_LENGTH_FRONT - EGO_LENGTH_REAR) / 2, self.d_e,
                   (EGO_LENGTH_FRONT + EGO_LENGTH_REAR) / 2, EGO_HALF_WIDTH, False)
            tracks = [ego] + [(q.s, q.d, q.half_l, q.half_w, q.pedestrian) for q in self.taken
                              if not q.parked]
            self._obstacles = (len(self.taken), stack_obstacles(tracks, self.grid, self.t))
        return self._obstacles[1]

    def react(self, p: _Path) -> _Path:
        """``p`` driven forward from its start, its speed capped by what is ahead of it
        (:func:`reactions.drive`). Its lateral wander follows the distance travelled, not
        the clock, so a vehicle that waits does not drift sideways; the band it checks is
        re-derived from the first pass and driven again once."""
        assert p.v_des is not None
        bend = self.bend_fwd if p.heading_sign > 0 else self.bend_bwd
        dt = np.diff(self.t)
        dist_des = np.concatenate([[0.0], np.cumsum((p.v_des[1:] + p.v_des[:-1]) / 2 * dt)])
        d = p.d
        for _ in range(2):
            s, why = drive(p.v_des, float(p.s[0]), d, p.heading_sign, p.half_l, p.half_w, self.t,
                           self.grid, self.obstacles(), self.road.s, bend)
            d = np.interp(np.abs(s - s[0]), dist_des, p.d)
        lim = np.maximum(self.width(s) / 2 - p.half_w - 0.25, 0.1)
        return _Path(s, np.clip(d, -lim, lim), p.heading_sign, p.half_l, p.half_w,
                     v_des=p.v_des, reaction=why)

    def cut_in(self, half_l: float, half_w: float) -> _Path | None:
        """Overtake on the right (or left) and merge in front of the ego vehicle."""
        rng, t = self.rng, self.t
        v_e = np.gradient(self.s_e, t)
        moving = np.flatnonzero((v_e > 3.0) & (t > 3.0) & (t < t[-1] - 4.0))
        if moving.size == 0:
            return None
        c = int(moving[int(rng.integers(moving.size))])
        tc = t[c]
        side = 1.0 if rng.uniform() < 0.3 else -1.0
        gap_final = EGO_LENGTH_FRONT + half_l + rng.uniform(3.0, 6.0)
        # longitudinal offset to the ego: closing in from far behind at 2 m/s, overtaking
        # within 4 s, merging ahead with gap_final, then slowly pulling away
        rel = np.interp(t, [tc - 60.0, tc - 5.0, tc - 1.0, tc + 1.5, tc + 60.0],
                        [-118.0, -8.0, gap_final - 1.0, gap_final, gap_final + 60.0])
        lat = side * (EGO_HALF_WIDTH + half_w + 1.2)
        # lateral: beside until clear ahead, then merge onto the ego's line within 2.5 s
        merge_t = np.interp(t, [tc - 1.0, tc + 1.5], [1.0, 0.0])
        s = self.s_e + rel + (EGO_LENGTH_FRONT - EGO_LENGTH_REAR) / 2
        d = self.d_e + lat * merge_t
        w = self.width(s)
        lim = np.maximum(w / 2 - half_w - 0.2, 0.1)
        return _Path(s, np.clip(d, -lim, lim), 1.0, half_l, half_w)

    def pedestrian(self) -> _Path:
        rng, t = self.rng, self.t
        mode = rng.choice(["walk", "stand", "cross", "cross", "edge"])
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        a = int(rng.integers(0, t.shape[0]))
        s_a = self.s_e[a] + rng.uniform(10.0, 70.0)
        fp = self.cfg.footpath_width_m
        if mode in ("walk", "edge"):
            v = _smooth_profile(rng, t, 0.8, 1.6, (4.0, 10.0), p_zero=0.15)
            sign = 1.0 if rng.uniform() < 0.5 else -1.0
            s = _integrate(v, t, a, s_a, sign)
            w = self.width(s)
            d = side * (w / 2 + rng.uniform(0.5, max(fp - 0.5, 0.6))) if mode == "walk" \
                else side * (w / 2 - rng.uniform(0.3, 0.7))
            d = d + 0.15 * np.sin(t * rng.uniform(0.2, 0.5))
            return _Path(s, np.asarray(d, float), sign, 0.3, 0.3, pedestrian=True)
        if mode == "stand":
            s = np.full(t.shape, s_a)
            w = self.width(s)
            d = side * (w / 2 + rng.uniform(-0.6, fp - 0.4))
            yaw = np.full(t.shape, rng.uniform(-math.pi, math.pi))
            return _Path(s, d, 1.0, 0.3, 0.3, yaw_rel=yaw, pedestrian=True)
        # cross: from one side to the other at time tc, anywhere (diagonally too)
        tc = rng.uniform(-2.0, t[-1])
        w0 = float(self.width(np.array([s_a]))[0])
        d0, d1 = side * (w0 / 2 + 0.8), -side * (w0 / 2 + 0.8)
        speed = rng.uniform(1.1, 1.8)
        dur = abs(d1 - d0) / speed
        ds = rng.uniform(-4.0, 4.0)
        f = np.clip((t - tc) / dur, 0.0, 1.0)
        s = s_a + ds * f
        d = d0 + (d1 - d0) * f
        idle = 0.0 if rng.uniform() < 0.5 else math.pi  # facing along the road when waiting
        yaw = np.where((f > 0) & (f < 1), math.atan2(d1 - d0, ds), idle)
        return _Path(s, d, 1.0, 0.3, 0.3, yaw_rel=yaw, pedestrian=True)

    def cause_path(self, tr: CauseTrack, tpl: Template) -> _Path:
        """The path of an agent the ego vehicle reacts to (planned with the ego's drive).

        A vehicle parked on the ego's line is moved towards the kerb, if need be, until
        the ego's actual path clears it by the margin :meth:`free` asks of everyone.
        """
        hl, hw = tpl.size[0] / 2, tpl.size[1] / 2
        if tr.kind == "pedestrian":
            direction = 1.0 if tr.d[-1] >= tr.d[0] else -1.0
            return _Path(tr.s, tr.d, 1.0, 0.3, 0.3, yaw_rel=np.full(tr.s.shape, direction * math.pi / 2),
                         pedestrian=True)
        if not tr.parked:
            return _Path(tr.s, tr.d, 1.0, hl, hw)
        c = self.chk
        es = self.s_e[c] + (EGO_LENGTH_FRONT - EGO_LENGTH_REAR) / 2
        ehl = (EGO_LENGTH_FRONT + EGO_LENGTH_REAR) / 2
        beside = np.abs(tr.s[c] - es) < ehl + hl + 1.5
        d = float(tr.d[0])
        if beside.any():
            d = max(d, float(self.d_e[c][beside].max()) + EGO_HALF_WIDTH + hw + 0.65)
        w = float(self.width(tr.s[:1])[0])
        d = min(d, w / 2 - hw - 0.05)
        return _Path(tr.s, np.full(tr.s.shape, d), 1.0, hl, hw, yaw_rel=np.zeros(tr.s.shape), parked=True)

    def parked(self, half_l: float, half_w: float, angled: bool) -> _Path:
        rng, t = self.rng, self.t
        reach = float(self.s_e[-1] - self.s_e[0]) + 80.0
        s0 = self.s_e[0] + rng.uniform(-10.0, reach)
        side = 1.0 if rng.uniform() < 0.65 else -1.0
        w = float(self.width(np.array([s0]))[0])
        ext = half_l if angled else half_w
        d0 = side * (w / 2 - ext - rng.uniform(0.05, 0.35))
        yaw = rng.uniform(0.5, 1.1) * side if angled else rng.normal(0, 0.04)
        if rng.uniform() < 0.3:
            yaw += math.pi
        n = t.shape[0]
        return _Path(np.full(n, s0), np.full(n, d0), 1.0, ext if angled else half_l,
                     half_w if not angled else half_l, yaw_rel=np.full(n, yaw), parked=True)


def _to_world(road: Road, p: _Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World x, y, yaw and the active flag of a road-coordinate path."""
    s = np.clip(p.s, 0.0, road.length)
    x, y = road.to_world(s, p.d)
    h = road.heading_at(s)
    active = (p.s > 1.0) & (p.s < road.length - 1.0)
    if p.yaw_rel is not None:
        return x, y, h + p.yaw_rel, active
    vx, vy = np.gradient(x), np.gradient(y)
    moving = np.hypot(vx, vy) > 1e-3
    yaw = np.where(moving, np.arctan2(vy, vx), np.nan)
    fallback = h + (0.0 if p.heading_sign > 0 else math.pi)
    # hold the last heading while stopped (forward fill), the road's before the first move
    idx = np.where(moving, np.arange(yaw.shape[0]), 0)
    np.maximum.accumulate(idx, out=idx)
    yaw = np.where(np.isnan(yaw[idx]), fallback, yaw[idx])
    return x, y, np.unwrap(yaw), active


def _make_agent(agent_id: int, kind: str, tpl: Template, road: Road, ego: EgoTrack, path: _Path,
                rng: np.random.Generator, parked: bool, event: int = -1) -> Agent:
    """An agent on a road-coordinate path: world track, walk phase and paint."""
    x, y, yaw, active = _to_world(road, path)
    speed = np.hypot(np.gradient(x), np.gradient(y)) / (ego.dt_ns * 1e-9)
    phase = np.cumsum(speed) * (ego.dt_ns * 1e-9) * (2 * math.pi / 1.3) + rng.uniform(0, 6.3)
    palette = _PAINT[kind]
    second = _SECOND.get(kind, [(40, 40, 40)])
    return Agent(
        id=agent_id, kind=kind, template=tpl,
        colour=srgb(palette[int(rng.integers(len(palette)))]) * rng.uniform(0.85, 1.1),
        colour2=srgb(second[int(rng.integers(len(second)))]),
        seed=int(rng.integers(1, 2**31 - 1)), parked=parked,
        x=x, y=y, yaw=yaw, phase=phase, active=active, event=event, reaction=path.reaction,
    )


def build_traffic(cfg: WorldConfig, road: Road, ego: EgoTrack, rng: np.random.Generator) -> Traffic:
    """Draw every agent's path (rejection sampling, up to 30 tries each) and mesh."""
    plan = _Planner(cfg, road, ego, rng)
    templates = {
        "car": car_template(), "auto": auto_template(), "bus": bus_template(),
        "truck": truck_template(), "two_wheeler": two_wheeler_template(),
    }
    speeds = {"car": (4.0, 13.0), "auto": (3.0, 10.0), "bus": (3.0, 10.0), "truck": (3.0, 9.0),
              "two_wheeler": (4.0, 14.0)}
    jobs: list[tuple[str, str]] = []
    veh_kinds = rng.choice(["car", "car", "car", "car", "auto", "auto", "auto", "bus", "truck"],
                           size=cfg.n_vehicles)
    jobs += [("cut_in", str(k)) for k in rng.choice(["car", "car", "auto", "two_wheeler"],
                                                     size=cfg.n_cut_ins)]
    moving = [("moving", str(k)) for k in veh_kinds] + [("moving", "two_wheeler")] * cfg.n_two_wheelers
    others = [("pedestrian", "pedestrian")] * cfg.n_pedestrians
    others += [("parked", str(k)) for k in rng.choice(["car", "car", "auto", "two_wheeler"],
                                                       size=cfg.n_parked)]
    # reactive vehicles react to what was placed before them: so pedestrians and parked
    # vehicles first (the same kinds are drawn; the paths are drawn in another order)
    jobs += others + moving if cfg.reactive_traffic else moving + others
    agents: list[Agent] = []
    for e_i, tr in enumerate(ego.causes):
        tpl = templates.get(tr.kind) or pedestrian_template(float(rng.uniform(0.9, 1.1)))
        path = plan.cause_path(tr, tpl)
        plan.taken.append(path)
        agents.append(_make_agent(len(agents) + 1, tr.kind, tpl, road, ego, path, rng,
                                  parked=tr.parked, event=e_i))
    dropped = 0
    for job, kind in jobs:
        tpl = templates.get(kind) or pedestrian_template(float(rng.uniform(0.85, 1.1)))
        hl, hw = tpl.size[0] / 2, tpl.size[1] / 2
        path = None
        for _ in range(30):
            if job == "moving":
                tw = kind == "two_wheeler"
                cand = plan.vehicle(hl, hw, speeds[kind], 1.2 if tw else 0.6,
                                    oncoming=rng.uniform() < 0.4)
                if cfg.reactive_traffic:
                    cand = plan.react(cand)
            elif job == "cut_in":
                cand = plan.cut_in(hl, hw)
            elif job == "pedestrian":
                cand = plan.pedestrian()
            else:
                cand = plan.parked(hl, hw, angled=kind == "two_wheeler" and rng.uniform() < 0.6)
            if cand is not None and plan.free(cand):
                path = cand
                break
        if path is None:
            dropped += 1
            continue
        plan.taken.append(path)
        agents.append(_make_agent(len(agents) + 1, kind, tpl, road, ego, path, rng,
                                  parked=job == "parked"))
    if dropped:
        log.debug("traffic: %d agents found no conflict-free path and were left out", dropped)
    return Traffic(agents, ego.t0_ns, ego.dt_ns)


def posed_mesh(agent: Agent, x: float, y: float, yaw: float, phase: float) -> np.ndarray:
    """World vertices (V, 3) of an agent at a pose, legs and arms swung by the walk phase."""
    tpl = agent.template
    v = tpl.mesh.vertices
    if agent.kind == "pedestrian":
        v = v.copy()
        g = tpl.mesh.group
        swing = 0.45 * math.sin(phase)
        for grp, pivot_z, ang in ((G_LEG_L, tpl.hip_z, swing), (G_LEG_R, tpl.hip_z, -swing),
                                  (G_ARM_L, tpl.shoulder_z, -0.6 * swing),
                                  (G_ARM_R, tpl.shoulder_z, 0.6 * swing)):
            m = g == grp
            c, s = math.cos(ang), math.sin(ang)
            px, pz = v[m, 0], v[m, 2] - pivot_z
            v[m, 0] = c * px + s * pz
            v[m, 2] = pivot_z - s * px + c * pz
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.empty_like(v)
    out[:, 0] = c * v[:, 0] - s * v[:, 1] + x
    out[:, 1] = s * v[:, 0] + c * v[:, 1] + y
    out[:, 2] = v[:, 2]
    return out
