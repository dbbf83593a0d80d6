"""MPC, pure-pursuit baseline, reference paths and the closed-loop simulator.

Closed loops run on a plant that is *not* the controller's model (``SimConfig.realistic``:
wheelbase and steering ratio 2 % off, 0.1 s steering and 0.3 s powertrain lag,
localisation and actuator noise). Template-chained paths use stand-in templates from
:func:`models.sim.arc_templates` (constant-curvature, constant-acceleration arcs); the
dataset's K-means templates replace them later.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from models.mpc import MPC, MPCConfig
from models.pure_pursuit import PurePursuit
from models.sim import (
    SimConfig,
    SyntheticPathConfig,
    arc_templates,
    chain_templates,
    initial_state,
    path_from_curvature,
    simulate,
    synthetic_path,
    template_sequence,
)
from models.vehicle import (
    ActuatorLimits,
    Powertrain,
    reference_from_waypoints,
    rollout,
)

RMS_TARGET_M = 0.2
TOL = 1e-9  # the applied commands are clipped onto the limits: no solver tolerance applies


def assert_within_limits(result, limits: ActuatorLimits) -> None:
    viol = result.violations(limits)
    assert all(v <= TOL for v in viol.values()), viol
    assert np.all((result.throttle >= 0) & (result.throttle <= 1))
    assert np.all((result.brake >= 0) & (result.brake <= 1))
    assert not np.any((result.throttle > 0) & (result.brake > 0)), "throttle and brake both pressed"


def fixed_speed_path(v: float, seed: int = 1) -> object:
    """About 25 s of curvy road at constant target speed ``v`` (no stops)."""
    cfg = SyntheticPathConfig(length_m=25.0 * v, speed_min_mps=v, speed_max_mps=v, stop_prob=0.0)
    return synthetic_path(seed, cfg)


# --------------------------------------------------------------------------- references


def test_speed_profile_from_waypoint_spacing():
    times = 0.5 * np.arange(1, 9)
    wp = np.stack([2.0 * np.arange(1, 9), np.zeros(8)], axis=1)  # 2 m apart every 0.5 s
    ref = reference_from_waypoints(wp, times)
    t = np.linspace(0.0, 4.0, 81)
    np.testing.assert_allclose(ref.speed_at(t), 4.0, atol=1e-9)
    np.testing.assert_allclose(ref.arc_at(t), 4.0 * t, atol=1e-9)
    assert ref.end_t == pytest.approx(4.0) and ref.end_s == pytest.approx(16.0, abs=0.11)
    inside = ref.s < ref.end_s - 0.5
    np.testing.assert_allclose(ref.v[inside], 4.0, atol=1e-6)
    np.testing.assert_allclose(ref.kappa, 0.0, atol=1e-9)
    np.testing.assert_allclose(ref.yaw, 0.0, atol=1e-9)


def test_speed_profile_accelerating_turning_and_stopping():
    times = 0.5 * np.arange(1, 9)
    # constant acceleration 1 m/s² from 5 m/s on a circle of radius 25 m
    s = 5.0 * times + 0.5 * times**2
    wp = np.stack([25 * np.sin(s / 25), 25 * (1 - np.cos(s / 25))], axis=1)
    ref = reference_from_waypoints(wp, times)
    t = np.linspace(0.5, 4.0, 36)
    np.testing.assert_allclose(ref.speed_at(t), 5.0 + t, atol=0.05)
    core = (ref.s > 2.0) & (ref.s < ref.end_s - 2.0)
    np.testing.assert_allclose(ref.kappa[core], 1 / 25, atol=2e-3)
    # a car that stops at x = 6 m after 2 s and stays
    x = np.array([2.0, 3.5, 4.5, 6.0, 6.0, 6.0, 6.0, 6.0])
    ref = reference_from_waypoints(np.stack([x, np.zeros(8)], axis=1), times)
    assert np.all(ref.speed_at(np.linspace(2.0, 4.0, 21)) < 1e-9)
    assert np.all(ref.v_t >= 0.0) and ref.arc_at(4.0) == pytest.approx(6.0, abs=1e-6)
    # a stopped car whose position jitters by centimetres: a stand-still reference
    rng = np.random.default_rng(0)
    ref = reference_from_waypoints(rng.normal(0.0, 0.03, (8, 2)), times)
    assert np.all(ref.v_t[ref.t <= 4.0] < 0.2) and np.all(np.abs(ref.yaw) < 1e-9)


def test_reference_rejects_bad_waypoints():
    times = 0.5 * np.arange(1, 9)
    wp = np.stack([np.arange(1.0, 9.0), np.zeros(8)], axis=1)
    bad = wp.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        reference_from_waypoints(bad, times)
    with pytest.raises(ValueError, match="increasing"):
        reference_from_waypoints(wp, times[::-1])
    with pytest.raises(ValueError, match="shape"):
        reference_from_waypoints(wp[:, :1], times)
    with pytest.raises(ValueError, match="times"):
        reference_from_waypoints(wp, times[:5])


def test_short_path_is_extended_by_holding_heading_and_braking():
    """A 1 s path (shorter than the 3 s horizon): straight on, braking to a stop."""
    ref = reference_from_waypoints(np.array([[5.0, 0.0], [10.0, 0.0]]), np.array([0.5, 1.0]))
    cmd = MPC().step(np.array([0.0, 0.0, 0.0, 10.0]), ref, 0.0)
    assert cmd.ok
    v = cmd.predicted[:, 3]
    assert v[-1] < 7.0 and np.all(np.diff(v) <= 1e-3), "the plan brakes past the path's end"
    np.testing.assert_allclose(cmd.predicted[:, 1:3], 0.0, atol=1e-3)  # heading held: straight on
    # extension: the reference brakes at 2 m/s² from 10 m/s, i.e. stops 5 s after the end
    assert ref.speed_at(1.0 + 2.5) == pytest.approx(5.0, abs=1e-6) and ref.speed_at(7.0) == 0.0
    res = simulate(MPC(), ref, SimConfig(duration_s=9.0))
    assert res.states[-1, 3] < 0.05, "the car comes to a stop"
    assert np.max(np.abs(res.lateral_error)) < 0.01 and not res.fallback.any()
    assert_within_limits(res, ActuatorLimits())


# --------------------------------------------------------------------------- closed loop


def test_creeping_path_does_not_wind_up_the_steering():
    """A standing car given a path of a few centimetres (a 'stay' template): the spline's curvature
    is noise, so the path is taken as straight and the wheel stays near centre (it reached
    ~410 deg before)."""
    creep = np.array([[0.096, -0.004], [0.108, -0.007], [0.113, -0.004], [0.117, 0.002], [0.123, 0.008],
                      [0.140, 0.004], [0.234, 0.004], [0.535, 0.010]])
    ref = reference_from_waypoints(creep, 0.5 * np.arange(1, 9))
    assert np.abs(ref.kappa[ref.s <= ref.end_s]).max() < 1e-9
    mpc = MPC()
    for _ in range(40):
        cmd = mpc.step(np.array([0.0, 0.0, 0.0, 0.0]), ref, 0.0)
    assert cmd.ok and abs(cmd.steering_wheel_deg) < 5.0
    # a real curve of a few metres keeps its curvature
    arc = reference_from_waypoints(np.c_[np.sin(np.linspace(0.1, 0.8, 8)) * 5, (1 - np.cos(np.linspace(0.1, 0.8, 8))) * 5],
                                   0.5 * np.arange(1, 9))
    assert np.abs(arc.kappa[arc.s <= arc.end_s]).max() > 0.15

@pytest.mark.parametrize("speed", [5.0, 10.0, 15.0])
def test_closed_loop_tracks_and_beats_pure_pursuit(speed):
    ref = fixed_speed_path(speed)
    cfg = SimConfig.realistic(seed=int(speed))
    mpc = simulate(MPC(), ref, cfg)
    pp = simulate(PurePursuit(), ref, cfg)
    assert mpc.lateral_rms <= RMS_TARGET_M, mpc.lateral_rms
    assert mpc.lateral_rms < pp.lateral_rms, (mpc.lateral_rms, pp.lateral_rms)
    assert not mpc.fallback.any()
    assert_within_limits(mpc, ActuatorLimits())
    assert_within_limits(pp, ActuatorLimits())
    v = mpc.states[:-1, 3][mpc.in_path]
    assert abs(np.median(v) - speed) < 0.5, "the speed follows the path's timing"


def test_closed_loop_mixed_speeds_with_stops():
    cfg = SyntheticPathConfig(length_m=300.0, stop_prob=0.5)
    ref = synthetic_path(0, cfg)
    stop_t = ref.t[(ref.v_t < 1e-6) & (ref.t < ref.end_t)]
    assert len(stop_t), "this seed's path has a stop"
    res = simulate(MPC(), ref, SimConfig.realistic(seed=2))
    pp = simulate(PurePursuit(), ref, SimConfig.realistic(seed=2))
    assert res.lateral_rms <= RMS_TARGET_M and res.lateral_rms < pp.lateral_rms
    assert_within_limits(res, ActuatorLimits())
    v = res.states[:-1, 3]
    during = (res.t > stop_t[0] + 0.5) & (res.t < stop_t[-1])
    assert v[during].min() < 0.1, "the car stops where the path stops"
    assert v[res.t > stop_t[-1] + 5.0].max() > 3.0, "and drives on afterwards"


def test_closed_loop_on_template_chained_path():
    templates = arc_templates()  # (105, 8, 2) stand-ins for the dataset's K-means templates
    assert templates.shape == (105, 8, 2)
    seq = template_sequence(templates, 8, seed=4)
    ref = chain_templates(templates, seq)
    assert ref.end_t == pytest.approx(32.0)
    cfg = SimConfig.realistic(seed=4)
    mpc = simulate(MPC(), ref, cfg)
    pp = simulate(PurePursuit(), ref, cfg)
    assert mpc.lateral_rms <= RMS_TARGET_M and mpc.lateral_rms < pp.lateral_rms
    assert_within_limits(mpc, ActuatorLimits())


def test_receding_ego_frame_paths_like_the_agent():
    """Every period a fresh 8-waypoint, 4 s path in the ego frame (DESIGN.md's traj_future)."""
    ref = synthetic_path(0, SyntheticPathConfig(length_m=200.0, stop_prob=0.5))
    cfg = dataclasses.replace(SimConfig.realistic(seed=8), ego_paths=True)
    mpc = simulate(MPC(), ref, cfg)
    pp = simulate(PurePursuit(), ref, cfg)
    assert mpc.lateral_rms <= RMS_TARGET_M and mpc.lateral_rms < pp.lateral_rms
    assert not mpc.fallback.any()
    assert_within_limits(mpc, ActuatorLimits())
    assert ref.project(mpc.states[-1, :2]) > ref.end_s - 1.0, "reaches the end of the drive"


def test_warm_started_solver_matches_fresh_setup():
    """Updating P/q/A/l/u in place gives the same closed loop as setting OSQP up each step."""
    ref = fixed_speed_path(10.0, seed=3)
    cfg = SimConfig(duration_s=12.0)
    warm = simulate(MPC(), ref, cfg)
    cold = simulate(MPC(config=MPCConfig(warm_start=False)), ref, cfg)
    np.testing.assert_allclose(warm.delta, cold.delta, atol=2e-3)
    np.testing.assert_allclose(warm.lateral_error, cold.lateral_error, atol=5e-3)


def test_plan_is_consistent_with_the_model_and_recovers_an_offset():
    """The QP's predicted states are the bicycle's rollout of its planned controls.

    On the first step the linearisation is around the feed-forward guess (a few cm off
    over 3 s); from then on around the previous plan (well under 1 cm).
    """
    ref = fixed_speed_path(10.0, seed=2)
    mpc = MPC()
    state = initial_state(ref) + np.array([0.0, 0.4, 0.05, -1.0])  # 0.4 m left of the path, slow
    res = simulate(mpc, ref, SimConfig(duration_s=6.0), state0=state)
    seen = res.commands
    gaps = []
    for cmd in seen:
        plan = rollout(cmd.predicted[0], cmd.info["controls"], mpc.config.dt_s, mpc.vehicle.wheelbase_m)
        gaps.append(np.abs(plan[:, :2] - cmd.predicted[:, :2]).max())
    assert gaps[0] < 0.15 and max(gaps[1:]) < 0.01, gaps[:5]
    assert seen[0].lateral_error_m == pytest.approx(0.4, abs=1e-3)
    assert seen[0].steering_wheel_rad < 0, "steers right, back towards the path"
    assert seen[0].steering_wheel_deg == pytest.approx(math.degrees(seen[0].road_wheel_rad * 13.3))
    assert np.all(np.abs(res.lateral_error[-20:]) < 0.05), "the offset is recovered"


def test_determinism_same_seed_same_result():
    ref = synthetic_path(11, SyntheticPathConfig(length_m=120.0))
    a = simulate(MPC(), ref, SimConfig.realistic(seed=5))
    b = simulate(MPC(), ref, SimConfig.realistic(seed=5))
    c = simulate(MPC(), ref, SimConfig.realistic(seed=6))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.delta, b.delta)
    assert not np.array_equal(a.states, c.states)
    np.testing.assert_array_equal(synthetic_path(11, SyntheticPathConfig(length_m=120.0)).x, ref.x)


# --------------------------------------------------------------------------- bad input


def test_u_turn_beyond_steering_limit_saturates_without_crashing():
    """A 3 m radius U-turn; the car's tightest turn is L / tan(35°) = 4.1 m."""
    ds = 0.1
    n_arc = int(math.pi * 3.0 / ds)
    kappa = np.concatenate([np.zeros(150), np.linspace(0, 1 / 3, 20), np.full(n_arc - 20, 1 / 3),
                            np.linspace(1 / 3, 0, 20), np.zeros(200)])
    ref = path_from_curvature(kappa, np.full(len(kappa), 3.0), ds)
    mpc = MPC()
    res = simulate(mpc, ref)
    assert_within_limits(res, mpc.limits)
    assert res.saturated.any(), "steering reported on its limit"
    assert res.lateral_max > 0.2, "the path cannot be followed: a large error is reported"
    assert max(c.predicted_lateral_max_m for c in res.commands) > 0.2, "the plan says so ahead of time"
    assert not res.fallback.any() and np.all(np.isfinite(res.states))


def test_infeasible_qp_falls_back_to_braking(caplog):
    """A hard speed cap the car cannot brake down to in one step makes the QP infeasible."""
    ref = fixed_speed_path(10.0)
    mpc = MPC(config=MPCConfig(speed_max_mps=10.0))
    mpc.reset(delta=0.05, accel=0.0)
    with caplog.at_level(logging.WARNING, logger="models.mpc"):
        cmd = mpc.step(np.array([0.0, 0.0, 0.0, 20.0]), ref, 0.0)
    assert cmd.status.startswith("fallback") and "infeasible" in cmd.status and not cmd.ok
    assert any("fallback braking" in r.getMessage() for r in caplog.records)
    assert cmd.throttle == 0.0 and cmd.brake > 0.0
    assert cmd.road_wheel_rad == pytest.approx(0.05), "steering held"
    lim = ActuatorLimits()
    assert cmd.accel_mps2 == pytest.approx(lim.jerk_min_mps3 * 0.1), "braking within the jerk limit"
    cmd2 = mpc.step(np.array([2.0, 0.0, 0.0, 19.9]), ref, 0.1)
    assert cmd2.accel_mps2 < cmd.accel_mps2 and cmd2.brake > cmd.brake, "keeps braking harder"
    # once the speed is within the cap the QP is solved again
    assert mpc.step(np.array([4.0, 0.0, 0.0, 9.0]), ref, 0.2).ok


def test_non_finite_reference_falls_back(caplog):
    ref = fixed_speed_path(10.0)
    broken = dataclasses.replace(ref, v_t=np.full_like(ref.v_t, np.nan))
    with caplog.at_level(logging.WARNING, logger="models.mpc"):
        cmd = MPC().step(initial_state(ref), broken, 0.0)
    assert cmd.status == "fallback: non-finite problem data" and cmd.throttle == 0.0
    assert any("non-finite" in r.getMessage() for r in caplog.records)


def test_solver_status_other_than_solved_falls_back(caplog):
    mpc = MPC(config=MPCConfig(max_iter=1))
    ref = fixed_speed_path(10.0)
    with caplog.at_level(logging.WARNING, logger="models.mpc"):
        cmd = mpc.step(initial_state(ref), ref, 0.0)
    assert cmd.status == "fallback: maximum iterations reached"
    assert cmd.brake > 0 and cmd.throttle == 0
    assert caplog.records and caplog.records[0].levelno == logging.WARNING


@pytest.mark.parametrize("controller", [MPC, PurePursuit])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_state_raises(controller, bad):
    ref = fixed_speed_path(5.0)
    state = initial_state(ref)
    state[2] = bad
    with pytest.raises(ValueError, match="non-finite.*yaw"):
        controller().step(state, ref, 0.0)
    with pytest.raises(ValueError, match="4 entries"):
        controller().step(np.zeros(3), ref, 0.0)


# --------------------------------------------------------------------------- actuators


def test_pedal_map_is_exclusive_bounded_and_inverts():
    pt = Powertrain()
    for v in (0.0, 5.0, 15.0, 30.0):
        for a in np.linspace(-10.0, 4.0, 57):
            thr, brk = pt.pedals(float(a), v)
            assert 0.0 <= thr <= 1.0 and 0.0 <= brk <= 1.0 and thr * brk == 0.0
            if thr < 1.0 and brk < 1.0 and not (v == 0.0 and a < 0):
                assert pt.acceleration(thr, brk, v) == pytest.approx(a, abs=1e-12)
    # coasting at 15 m/s decelerates by rolling resistance + drag, documented coefficients
    assert pt.resistance(15.0) == pytest.approx(9.81 * 0.015 + 2.8e-4 * 225)
