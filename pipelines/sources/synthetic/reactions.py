"""Traffic that reacts to what is ahead of it, as the ego vehicle does.

A moving vehicle of the synthetic world draws the speed it would like to drive (its
``v_des``, from :func:`pipelines.sources.synthetic.agents._smooth_profile`) and its
lateral wander; this module then drives it forward in time and caps that speed by
what is in front of it, so its stops and slow-downs have visible causes too:

``free``             nothing ahead: its own speed
``bend``             the road curves ahead: speed capped by lateral acceleration
                     (the ego's ``A_LAT``), braking before the bend
``follow``           a slower moving agent ahead in its band (a vehicle, the ego):
                     a time headway of ``HEADWAY_S``
``stop_vehicle``     a standing vehicle ahead in its band (parked on its line, stopped
                     in a queue, the ego waiting): it stops ``STANDSTILL_GAP_M`` behind
``stop_pedestrian``  a pedestrian in its band ahead, or about to step into it

Only what was placed before it counts (the ego, the agents the ego reacts to, scripted
cut-ins, pedestrians, then moving vehicles in the order drawn), and the rejection
sampling in :mod:`agents` still checks every path against everything else: oncoming
traffic and vehicles parked at the kerb are not reacted to, a path that would run into
them is drawn again. Potholes slow the ego only; vehicles do not steer around anything.

Longitudinal motion is integrated on a ``STEP_S`` grid and interpolated to the ego's
tick grid; the lateral path is the drawn one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pipelines.sources.synthetic.ego import curve_speed_cap

REACTIONS = ("free", "bend", "follow", "stop_vehicle", "stop_pedestrian")
REACTION_ID = {r: i for i, r in enumerate(REACTIONS)}

STEP_S = 0.1  # s, integration step of the longitudinal motion
HEADWAY_S = 1.0  # s, time gap kept to a moving agent ahead
STANDSTILL_GAP_M = 2.0  # m, bumper to bumper behind a standing agent or a pedestrian
A_PLAN = 2.0  # m/s^2, deceleration the caps are planned with
A_BRAKE_MAX = 4.5  # m/s^2, the firmest braking a vehicle does
A_ACCEL = 1.5  # m/s^2, its strongest acceleration
RESPONSE_S = 0.5  # s, time constant of speeding up towards the capped speed
LATERAL_MARGIN_M = 0.4  # m, extra half-width an agent ahead must clear to be passed
PEDESTRIAN_LOOKAHEAD_S = 1.5  # s, a pedestrian entering the band this soon already counts
STANDING_MPS = 0.5  # m/s, an agent ahead slower than this is standing
SEE_M = 80.0  # m, how far ahead a driver reacts to anything


@dataclass
class Obstacles:
    """What a vehicle reacts to, on the integration grid ``(Q, K)``: centre arc length
    ``s`` and lateral offset ``d`` (m), speed along +s ``v`` (m/s), half length and
    half width (Q,) (m), and whether each is a pedestrian (Q,)."""

    s: np.ndarray
    d: np.ndarray
    v: np.ndarray
    half_l: np.ndarray
    half_w: np.ndarray
    pedestrian: np.ndarray

    @cached_property
    def lists(self) -> tuple[list[list[float]], list[list[float]]]:
        """``s`` and ``v`` as nested Python lists (made once, for :func:`drive`'s loop)."""
        return self.s.tolist(), self.v.tolist()

    @classmethod
    def empty(cls, k: int) -> Obstacles:
        z = np.zeros((0, k))
        return cls(z, z, z, np.zeros(0), np.zeros(0), np.zeros(0, bool))


def coarse_index(n_ticks: int, dt_s: float) -> np.ndarray:
    """Tick indices (K,) of the integration grid: every ``STEP_S`` and the last tick."""
    step = max(int(round(STEP_S / dt_s)), 1)
    idx = np.arange(0, n_ticks, step)
    return idx if idx[-1] == n_ticks - 1 else np.append(idx, n_ticks - 1)


def stack_obstacles(tracks: list[tuple[np.ndarray, np.ndarray, float, float, bool]],
                    idx: np.ndarray, t: np.ndarray) -> Obstacles:
    """Obstacles from ``(s, d, half_l, half_w, is_pedestrian)`` tracks on the tick grid
    ``t`` (s), sampled at the integration grid's tick indices ``idx`` (K,)."""
    if not tracks:
        return Obstacles.empty(idx.shape[0])
    s = np.stack([np.asarray(tr[0], float)[idx] for tr in tracks])
    d = np.stack([np.asarray(tr[1], float)[idx] for tr in tracks])
    v = np.gradient(s, t[idx], axis=1) if idx.shape[0] > 1 else np.zeros_like(s)
    return Obstacles(s, d, v, np.array([tr[2] for tr in tracks], float),
                     np.array([tr[3] for tr in tracks], float), np.array([tr[4] for tr in tracks], bool))


def bend_caps(road_s: np.ndarray, curvature: np.ndarray, a_lat: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed caps (m/s) over the road's samples for travel towards +s and towards -s:
    lateral acceleration ``a_lat`` (m/s^2) in the bend itself, braking at ``A_PLAN``
    before it."""
    cap = curve_speed_cap(curvature, a_lat)
    ds = np.diff(road_s)
    # towards -s is towards +s on the reversed road
    return _brake_before(cap, ds), _brake_before(cap[::-1], ds[::-1])[::-1]


def _brake_before(cap: np.ndarray, ds: np.ndarray) -> np.ndarray:
    """``cap`` (m/s) lowered so that each sample can still brake at ``A_PLAN`` to every later
    one's; ``ds``: the gaps (m) between samples."""
    out = cap.copy()
    for j in range(out.shape[0] - 2, -1, -1):
        out[j] = min(out[j], math.sqrt(out[j + 1] ** 2 + 2 * A_PLAN * ds[j]))
    return out


def _at(values: list[float], s0: float, ds: float, s: float) -> float:
    """Linear interpolation of ``values`` sampled every ``ds`` metres from ``s0`` at ``s``."""
    n = len(values)
    if n == 1:
        return values[0]
    f = min(max((s - s0) / ds, 0.0), n - 1.0)
    j = min(int(f), n - 2)
    return values[j] + (values[j + 1] - values[j]) * (f - j)


def drive(v_des: np.ndarray, s0: float, d: np.ndarray, sign: float, half_l: float, half_w: float,
          t: np.ndarray, idx: np.ndarray, obstacles: Obstacles, road_s: np.ndarray,
          bend_cap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drive one vehicle forward in time, reacting to ``obstacles``.

    ``v_des``: (n,) the speed it would like (m/s) and ``d``: (n,) its lateral offset (m),
    both on the tick grid ``t`` (n,) (s); ``s0``: its centre's arc length at ``t[0]`` (m);
    ``sign``: +1 drives towards +s, -1 towards -s; ``idx``: (K,) the integration grid's
    tick indices (:func:`coarse_index`); ``bend_cap``: the road's cap for its direction
    (:func:`bend_caps`) over ``road_s``.

    Returns its centre's arc length (n,) (m) and the reaction id per tick (n,) int8
    (:data:`REACTIONS`).
    """
    k_n = idx.shape[0]
    tk = t[idx]
    dk = d[idx]
    # which obstacles are in its band, per step (the lateral paths are known ahead)
    band = (obstacles.half_w[:, None] + half_w + LATERAL_MARGIN_M)
    overlap = np.abs(obstacles.d - dk[None, :]) < band
    if obstacles.pedestrian.any() and k_n > 1:
        look = max(int(round(PEDESTRIAN_LOOKAHEAD_S / max(float(tk[1] - tk[0]), 1e-6))), 1)
        ahead_d = obstacles.d[:, np.minimum(np.arange(k_n) + look, k_n - 1)]
        overlap |= obstacles.pedestrian[:, None] & (np.abs(ahead_d - dk[None, :]) < band)
    # the loop runs on Python floats: a handful of obstacles per step, where numpy's
    # per-call overhead would cost more than the arithmetic
    ks, qs = np.nonzero(overlap.T)  # sorted by step
    bounds = np.searchsorted(ks, np.arange(k_n + 1)).tolist()
    qs_l = qs.tolist()
    in_band = [qs_l[bounds[k]:bounds[k + 1]] for k in range(k_n)]
    obs_s, obs_v = obstacles.lists
    obs_hl, obs_ped = obstacles.half_l.tolist(), obstacles.pedestrian.tolist()
    want_l = v_des[idx].tolist()
    tk_l = tk.tolist()
    r0, dr = float(road_s[0]), float(road_s[1] - road_s[0]) if road_s.shape[0] > 1 else 1.0
    bend_l = bend_cap.tolist()
    free_id, bend_id = REACTION_ID["free"], REACTION_ID["bend"]
    follow_id, stop_v_id, stop_p_id = REACTION_ID["follow"], REACTION_ID["stop_vehicle"], REACTION_ID["stop_pedestrian"]
    s_out = [0.0] * k_n
    r_out = [free_id] * k_n
    s, v = float(s0), want_l[0]
    for k in range(k_n):
        s_out[k] = s
        cap, why = want_l[k], free_id
        bend = min(_at(bend_l, r0, dr, s), _at(bend_l, r0, dr, s + sign * v * STEP_S))  # here and a step on
        if bend < cap:
            cap, why = bend, bend_id
        for q in in_band[k]:
            rel = sign * (obs_s[q][k] - s)
            gap = rel - half_l - obs_hl[q]
            if rel <= 0.0 or gap >= SEE_M:
                continue
            ped = obs_ped[q]
            along = sign * obs_v[q][k]
            if not ped and along <= -STANDING_MPS:
                continue  # oncoming traffic is not waited for: its path and this one were drawn clear
            lead = 0.0 if ped else max(along, 0.0)
            room = gap - STANDSTILL_GAP_M - HEADWAY_S * lead
            c = math.sqrt(max(lead * lead + 2 * A_PLAN * room, 0.0))
            if c < cap:
                cap = c
                why = stop_p_id if ped else stop_v_id if lead < STANDING_MPS else follow_id
        r_out[k] = why
        if k == 0:
            v = min(v, cap)  # it enters the recording already driving as it should
        if k + 1 == k_n:
            break
        h = tk_l[k + 1] - tk_l[k]
        # down to the cap at once (within the brakes), up to it smoothly
        acc = max((cap - v) / h, -A_BRAKE_MAX) if cap < v else min((cap - v) / RESPONSE_S, A_ACCEL)
        v_next = max(v + acc * h, 0.0)
        s += sign * (v + v_next) / 2 * h
        v = v_next
    s_out = np.asarray(s_out)
    r_out = np.asarray(r_out, np.int8)
    s_ticks = np.interp(t, tk, s_out)
    r_ticks = r_out[np.clip(np.searchsorted(idx, np.arange(t.shape[0]), side="right") - 1, 0, k_n - 1)]
    return s_ticks, r_ticks
