"""Synthetic traffic reacts to what is ahead of it: moving vehicles slow for bends, follow
slower traffic and stop behind standing vehicles and for pedestrians in their way, and
the ground truth says why at every frame (#22 item 1: "other agents do the same")."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.sources.synthetic import WorldConfig
from pipelines.sources.synthetic.reactions import (
    A_ACCEL,
    REACTION_ID,
    STANDSTILL_GAP_M,
    coarse_index,
    drive,
    stack_obstacles,
)
from pipelines.sources.synthetic.world import build_world

DT = 0.01  # s, the ego's 100 Hz tick grid
T = np.arange(0.0, 20.0 + DT / 2, DT)
IDX = coarse_index(T.shape[0], DT)
ROAD_S = np.arange(0.0, 400.0, 0.5)
STRAIGHT = np.full(ROAD_S.shape, np.inf)  # no bend caps anywhere
HL, HW = 2.1, 0.9  # a car's half length and half width (m)


def _drive(obstacles, v=10.0, s0=0.0, d=0.0, sign=1.0, bend=STRAIGHT):
    return drive(np.full(T.shape, v), s0, np.full(T.shape, d), sign, HL, HW, T, IDX,
                 stack_obstacles(obstacles, IDX, T), ROAD_S, bend)


def _standing(s, d=0.0, ped=False):
    return (np.full(T.shape, s), np.full(T.shape, d), 0.3 if ped else HL, 0.3 if ped else HW, ped)


def test_a_free_road_is_driven_at_the_speed_wanted():
    s, why = _drive([])
    assert np.allclose(s, 10.0 * T, atol=1e-6)
    assert (why == REACTION_ID["free"]).all()


def test_it_stops_behind_a_standing_vehicle_in_its_band():
    s, why = _drive([_standing(100.0)])
    gap = 100.0 - HL - (s + HL)  # bumper to bumper
    assert gap.min() > STANDSTILL_GAP_M - 0.6, gap.min()
    assert gap[-1] < STANDSTILL_GAP_M + 1.0  # and does stop close behind it
    assert np.ptp(s[-100:]) < 1e-6
    assert why[-1] == REACTION_ID["stop_vehicle"]
    # it starts braking a braking distance ahead, not at the last moment
    assert why[0] == REACTION_ID["free"]


def test_what_is_beside_or_oncoming_is_not_waited_for():
    beside = _standing(100.0, d=HW + HW + 0.6)  # clear of its band
    onc_s = 300.0 - 8.0 * T
    oncoming = (onc_s, np.zeros(T.shape), HL, HW, False)  # head-on: drawn clear by rejection
    s, why = _drive([beside, oncoming])
    assert np.allclose(s, 10.0 * T, atol=1e-6)
    assert (why == REACTION_ID["free"]).all()


def test_it_follows_a_slower_vehicle_at_a_time_headway():
    lead_s = 40.0 + 5.0 * T
    s, why = _drive([(lead_s, np.zeros(T.shape), HL, HW, False)])
    v = np.gradient(s, T)
    assert abs(v[-1] - 5.0) < 0.2
    gap = lead_s - s - 2 * HL
    assert gap.min() > STANDSTILL_GAP_M
    assert why[-1] == REACTION_ID["follow"]


def test_it_stops_for_a_pedestrian_stepping_into_its_band_and_goes_on_after():
    # crossing at s = 120 m from d = +4 m to -4 m at 1 m/s, from t = 11 s (the car ~30 m away)
    d_ped = np.clip(4.0 - 1.0 * np.maximum(T - 11.0, 0.0), -4.0, 4.0)
    ped = (np.full(T.shape, 120.0), d_ped, 0.3, 0.3, True)
    s, why = _drive([ped], v=8.0)
    in_band = np.abs(d_ped) < HW + 0.3 + 0.4
    assert in_band.any() and (s[in_band] + HL < 120.0 - 0.3).all()  # short of them while in its way
    stopped = np.flatnonzero(why == REACTION_ID["stop_pedestrian"])
    assert stopped.size > 0
    # a planned stop: braking starts from cruise, and it waits standing
    v = np.gradient(s, T)
    assert v[stopped[0]] > 7.5 and v[stopped].min() < 0.05
    assert why[-1] == REACTION_ID["free"] and np.gradient(s, T)[-1] > 0.5  # moving off again


def test_it_slows_before_a_bend_and_keeps_to_its_cap():
    from pipelines.sources.synthetic.reactions import bend_caps

    curvature = np.where((ROAD_S > 150.0) & (ROAD_S < 190.0), 0.1, 0.0)
    fwd, bwd = bend_caps(ROAD_S, curvature, 2.2)
    cap_in_bend = np.sqrt(2.2 / 0.1)
    s, why = _drive([], v=12.0, s0=100.0, bend=fwd)
    v = np.gradient(s, T)
    inside = (s > 150.0) & (s < 190.0)
    assert inside.any() and v[inside].max() < cap_in_bend + 0.3  # 0.1 s steps
    assert (why[(s > 150.0) & (s < 188.0)] == REACTION_ID["bend"]).all()
    assert (why[(s > 145.0) & (s < 149.0)] == REACTION_ID["bend"]).all()  # braking before it
    assert v[s > 200.0].max() > cap_in_bend + 1.0  # and speeding up after it
    # the other direction brakes before the bend too (lower s comes next)
    s2, why2 = _drive([], v=12.0, s0=390.0, sign=-1.0, bend=bwd)
    inside2 = (s2 > 150.0) & (s2 < 190.0)
    assert inside2.any() and (-np.gradient(s2, T))[inside2].max() < cap_in_bend + 0.3
    v_steps = np.diff(s[IDX]) / np.diff(T[IDX])  # speeding up after it within A_ACCEL
    assert (np.diff(v_steps) / np.diff(T[IDX])[1:]).max() <= A_ACCEL + 1e-6


@pytest.fixture(scope="module")
def worlds():
    return {s: build_world(WorldConfig(seed=s, frames=200)) for s in range(1, 7)}


def test_every_standing_vehicle_waits_for_something_ahead(worlds):
    """In whole worlds, a reactive vehicle only stands still with a stop (or a slow
    leader) recorded, and that agent is ahead of it in its band then."""
    n_reactive = n_stand = 0
    for seed, w in worlds.items():
        t = (w.ego.t_ns - w.ego.t0_ns) * 1e-9
        others = w.traffic.agents
        for a in w.traffic.agents:
            if a.reaction is None:
                continue
            n_reactive += 1
            v = np.hypot(np.gradient(a.x), np.gradient(a.y)) / np.gradient(t)
            # standing, and still standing a step later (the step it moves off already carries
            # its next reaction)
            later = np.concatenate([v[10:], np.full(10, np.inf)])
            stand = np.flatnonzero(a.active & (v < 0.05) & (later < 0.05))
            if stand.size == 0:
                continue
            n_stand += 1
            waits = {REACTION_ID["stop_vehicle"], REACTION_ID["stop_pedestrian"], REACTION_ID["follow"]}
            assert set(a.reaction[stand].tolist()) <= waits, f"seed {seed}: agent {a.id} stands for nothing"
            k = int(stand[len(stand) // 2])
            fwd = np.array([np.cos(a.yaw[k]), np.sin(a.yaw[k])])
            ahead = []
            for o in [*others, None]:
                if o is a:
                    continue
                ox, oy = (w.ego.x[k], w.ego.y[k]) if o is None else (o.x[k], o.y[k])
                rel = np.array([ox - a.x[k], oy - a.y[k]])
                along, across = float(rel @ fwd), float(abs(rel[0] * fwd[1] - rel[1] * fwd[0]))
                if 0.0 < along < 25.0 and across < 3.5:
                    ahead.append(along)
            assert ahead, f"seed {seed}: agent {a.id} stands at tick {k} with nothing ahead"
    assert n_reactive > 60
    assert n_stand >= 2, "no vehicle in six worlds ever waited for anything"


def test_reactions_are_recorded_and_can_be_switched_off(worlds):
    seen = set()
    for w in worlds.values():
        for a in w.traffic.agents:
            if a.reaction is not None:
                assert a.reaction.shape == a.x.shape
                seen |= set(np.unique(a.reaction).tolist())
            else:  # parked, pedestrians, the ego's causes and scripted cut-ins keep their paths
                assert a.kind not in ("bus", "truck"), "a moving bus or truck does not react"
    assert {REACTION_ID["free"], REACTION_ID["follow"], REACTION_ID["stop_pedestrian"]} <= seen
    off = build_world(WorldConfig(seed=1, frames=200, reactive_traffic=False))
    assert all(a.reaction is None for a in off.traffic.agents)
    again = build_world(WorldConfig(seed=1, frames=200))
    for a, b in zip(worlds[1].traffic.agents, again.traffic.agents, strict=True):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.reaction, b.reaction)
