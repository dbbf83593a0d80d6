"""Why the synthetic ego vehicle does what it does: causes its camera can see.

A world model can only learn to predict a stop or a swerve if something in the frames
announces it. So the ego vehicle changes its speed or its path for visible reasons,
and the ground truth says which one held at every instant:

``free``             nothing ahead: cruise at the recording's speed
``bend``             the road curves ahead: speed capped by lateral acceleration, with
                     braking before the bend
``pothole``          a pothole on the ego's line ahead: slow to ``POTHOLE_SPEED_MPS``
``stop_pedestrian``  a pedestrian steps off the kerb ahead and crosses; the ego brakes
                     and waits until the pedestrian has left its path
``stop_vehicle``     a vehicle stands on the ego's line ahead (hazard stop); the ego
                     stops behind it and moves off when it does
``follow``           that vehicle, now driving slower than the ego would, is ahead
``swerve``           a vehicle parked on the ego's line; the ego pulls around it
``unexplained``      a speed change with no visible cause (``random_speed_changes`` per
                     minute, rare by default), so the data says how often that happens

Causes are planned in road coordinates ``(s, d)`` before the drive (where each one is)
and resolved during it (when the pedestrian steps out, when the vehicle drives off);
:mod:`pipelines.sources.synthetic.agents` then puts the agent that causes each event
into the traffic, on exactly the path the ego vehicle reacted to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

CAUSES = ("free", "bend", "pothole", "stop_pedestrian", "stop_vehicle", "follow", "swerve",
          "unexplained")
CAUSE_ID = {c: i for i, c in enumerate(CAUSES)}

A_CAUSE_BRAKE = 2.5  # m/s^2, deceleration planned for a pedestrian stepping out
POTHOLE_SPEED_MPS = 3.5  # speed over a pothole on the ego's line
POTHOLE_MIN_M = 0.4  # potholes shorter than this along a wheel track are driven over
STOP_GAP_M = 2.5  # front bumper to the stopped vehicle's rear / the crossing line, metres
PED_CLEARANCE_M = 0.8  # the pedestrian must be this far beyond the ego's side to go on
A_BRAKE_FOLLOW = 1.8  # m/s^2, the ego's planned braking behind a vehicle
LEAD_ACCEL = 1.5  # m/s^2, the stopped vehicle moving off
SWERVE_CLEARANCE_M = 1.0  # lateral gap the ego plans to a parked vehicle on its line
CAUSE_VEHICLES = {"car": (2.1, 0.875), "auto": (1.35, 0.68)}  # half length, half width (m)


@dataclass
class Crossing:
    """A pedestrian who steps off the kerb ahead of the ego vehicle and crosses.

    ``s``: arc length of the crossing line (m); ``d0``/``d1``: lateral start and end
    (m, + left); ``speed``: walking speed (m/s); ``ego_d``: the ego's lateral offset
    at ``s``; ``ego_half_width``: half the ego's width (m). ``t_step`` (s from the first tick) is set when the ego comes within its
    braking distance; ``nan`` until then.
    """

    s: float
    d0: float
    d1: float
    speed: float
    ego_d: float
    ego_half_width: float
    t_step: float = math.nan

    @property
    def direction(self) -> float:
        return 1.0 if self.d1 > self.d0 else -1.0

    def t_clear(self) -> float:
        """Time (s) the pedestrian has left the ego's path (beyond its far side)."""
        far = self.ego_d + self.direction * (self.ego_half_width + 0.3 + PED_CLEARANCE_M)
        return self.t_step + abs(far - self.d0) / self.speed

    def limit(self, t: float, s_front: float, v: float) -> float:
        """Speed cap (m/s) it puts on the ego at time ``t`` with its front at ``s_front``."""
        gap = self.s - STOP_GAP_M - s_front
        if math.isnan(self.t_step):
            if gap > v * v / (2 * A_CAUSE_BRAKE) + 4.0 or gap < -1.0:
                return math.inf
            self.t_step = t  # steps out now: just far enough ahead for a firm stop
        if t >= self.t_clear() or gap < -1.0:
            return math.inf
        return 0.0 if gap < 0.6 else math.sqrt(2 * A_CAUSE_BRAKE * (gap - 0.5))

    def track(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) on the tick grid ``t`` (s): standing at the kerb, crossing, standing."""
        if math.isnan(self.t_step):  # the ego never came close: they only wait at the kerb
            return np.full(t.shape, self.s), np.full(t.shape, self.d0)
        walked = np.clip((t - self.t_step) * self.speed, 0.0, abs(self.d1 - self.d0))
        return np.full(t.shape, self.s), self.d0 + self.direction * walked


@dataclass
class StandingVehicle:
    """A vehicle standing on the ego's line ahead; once the ego has waited behind it for
    ``hold_s`` it moves off at ``LEAD_ACCEL`` to ``cruise`` (m/s) and drives ahead.

    ``s_rear``: its rear bumper's arc length (m), advanced by :meth:`step`.
    """

    kind: str
    s_rear: float
    hold_s: float
    cruise: float
    v: float = 0.0
    t_go: float = math.inf
    s_track: list[float] = field(default_factory=list)

    def limit(self, t: float, s_front: float, v_ego: float) -> float:
        gap = self.s_rear - STOP_GAP_M - s_front
        if gap > 80.0:
            return math.inf
        if math.isinf(self.t_go) and v_ego == 0.0 and gap < 3.0:
            self.t_go = t + self.hold_s
        if self.v == 0.0:
            return 0.0 if gap < 0.6 else math.sqrt(2 * A_BRAKE_FOLLOW * (gap - 0.5))
        # moving: keep a one-second headway, brake in time if it slows
        room = gap - 0.5 - 1.0 * self.v
        return math.sqrt(max(self.v * self.v + 2 * A_BRAKE_FOLLOW * room, 0.0))

    def step(self, t: float, dt: float, v_cap: float) -> None:
        """Advance by ``dt`` seconds; ``v_cap``: the road's speed limit at its position."""
        self.s_track.append(self.s_rear)
        if t < self.t_go:
            return
        target = min(self.cruise, v_cap)
        acc = float(np.clip(1.2 * (target - self.v), -3.0, LEAD_ACCEL))
        v_next = max(self.v + acc * dt, 0.0)
        self.s_rear += (self.v + v_next) / 2 * dt
        self.v = v_next


@dataclass
class ParkedInPath:
    """A vehicle parked on the ego's line at arc length ``s`` (m), its centre at ``d``
    (m, + left); the ego's path is bent around it before the drive."""

    kind: str
    s: float
    d: float


@dataclass
class CauseTrack:
    """The agent behind an ego event, on the ego's tick grid: template ``kind``, the
    ``cause`` it produces, its centre in road coordinates ``s``, ``d`` ((K+1,), metres)."""

    kind: str
    cause: str
    s: np.ndarray
    d: np.ndarray
    parked: bool = False


def pothole_samples(road, off: np.ndarray, density: float, step: float = 0.1) -> np.ndarray:
    """(n,) bool over the road's centreline samples: where the ego slows for a pothole
    under a wheel track of its planned line (``off``: (n,) lateral offset, metres).

    Wheel tracks are +-0.75 m from the line; a pothole counts when it is at least
    ``POTHOLE_MIN_M`` long along it (smaller ones are driven over). The slow stretch
    runs from 1 m before the hole to 3 m after it.
    """
    from pipelines.sources.synthetic.textures import pothole_mask

    s = np.arange(float(road.s[0]), float(road.s[-1]), step)
    d = np.interp(s, road.s, off)
    hole = pothole_mask(s, d - 0.75, density) | pothole_mask(s, d + 0.75, density)
    slow = np.zeros(road.s.shape[0], bool)
    idx = np.flatnonzero(hole)
    if idx.size == 0:
        return slow
    cut = np.flatnonzero(np.diff(idx) > 3)
    for a, b in zip(np.r_[idx[0], idx[cut + 1]], np.r_[idx[cut], idx[-1]], strict=True):
        if (b - a + 1) * step >= POTHOLE_MIN_M:
            slow |= (road.s >= s[a] - 1.0) & (road.s <= s[b] + 3.0)
    return slow
