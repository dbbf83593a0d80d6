"""Tracking and visual odometry, measured against ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from autolabel.geometry import align, evaluate, read_kitti_poses, to44, umeyama
from autolabel.tracking import KLTTracker, TrackerConfig, draw_tracks, track
from autolabel.two_view import textbook_vo
from autolabel.vo import DYNAMIC, LOST, NO_FEATURES, OK, STATIONARY, run_vo
from autolabel.vo_config import VOConfig


def textured(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_tracks_follow_a_known_shift_with_stable_ids():
    base = textured(300, 400)
    frames = []
    for k in range(6):
        M = np.float32([[1, 0, 2.0 * k], [0, 1, 1.0 * k]])
        frames.append(cv2.warpAffine(base, M, (400, 300), borderMode=cv2.BORDER_REFLECT)[30:270, 40:360])
    t = track(frames, TrackerConfig(max_corners=500))
    f0 = t["frame"] == 0
    f5 = t["frame"] == 5
    common, i0, i5 = np.intersect1d(t["track_id"][f0], t["track_id"][f5], return_indices=True)
    assert len(common) > 200, "most corners survive 5 frames of a small shift"
    du = t["u"][f5][i5] - t["u"][f0][i0]
    dv = t["v"][f5][i5] - t["v"][f0][i0]
    assert np.median(np.abs(du - 10.0)) < 0.1 and np.median(np.abs(dv - 5.0)) < 0.1
    pic = draw_tracks(cv2.cvtColor(frames[5], cv2.COLOR_GRAY2RGB), t, 5)
    assert pic.shape == (240, 320, 3)


def test_forward_backward_check_drops_inconsistent_points():
    a = textured(seed=1)
    b = textured(seed=2)  # unrelated image: nothing should track consistently
    tr = KLTTracker(TrackerConfig(max_corners=400, redetect_fraction=0.0))
    ids0, _ = tr.step(a)
    ids1, _ = tr.step(b)
    assert len(ids0) > 100 and len(np.intersect1d(ids0, ids1)) < 0.2 * len(ids0)


def test_blank_frames_give_no_tracks():
    tr = KLTTracker()
    ids, pts = tr.step(np.zeros((100, 200), np.uint8))
    assert len(ids) == 0 and pts.shape == (0, 2)


@pytest.fixture(scope="module")
def kitti_tracks():
    from pipelines.sources.kitti import KittiRecording
    from tests.conftest import shared

    rec = KittiRecording(shared("kitti06"))
    tr = KLTTracker()
    seq = [tr.step(img) for _, img in rec.frames()]
    return rec, seq


def test_kitti06_vo_beats_the_textbook_method(kitti_tracks):
    """Median of 10 runs (all tracks, then 2 % of them dropped, seeded): one run alone is luck."""
    from autolabel.tracking import drop_tracks

    cv2.setRNGSeed(0)
    rec, seq = kitti_tracks
    gt = to44(rec.poses())
    res = run_vo(seq, rec.camera.K)
    ours, textbook = [], []
    for r in range(10):
        s = drop_tracks(seq, 0.02, r)
        ours.append(evaluate((res if r == 0 else run_vo(s, rec.camera.K)).poses, gt).ate_sim3_m)
        textbook.append(evaluate(textbook_vo(s, rec.camera.K), gt).ate_sim3_m)
    assert np.median(ours) <= 0.05, ours
    # measured: median 0.040 m (runs 0.033-0.077) vs textbook 0.052 m: the textbook method's
    # figure moves as much as ours when tracks go missing
    assert np.median(ours) < np.median(textbook), (ours, textbook)
    assert np.all(np.isfinite(res.poses)) and np.all(np.isfinite(res.causal))
    # the causal estimate is a real estimate too once initialised
    ok = res.valid
    causal = evaluate(res.causal[ok], gt[ok], fps=10)
    assert causal.ate_sim3_m < 0.3
    assert (res.flags == OK).sum() >= 45


def test_vo_flags_blank_and_frozen_frames_without_poisoning(kitti_tracks):
    cv2.setRNGSeed(0)
    rec, _ = kitti_tracks
    frames = [img for _, img in rec.frames(range(20))]
    # frames 8-10: frozen camera (frame 7 repeated); frames 14-16: black (no texture)
    seq_frames = frames[:8] + [frames[7]] * 3 + frames[8:11] + [np.zeros_like(frames[0])] * 3 + frames[11:14]
    tr = KLTTracker()
    seq = [tr.step(f) for f in seq_frames]
    res = run_vo(seq, rec.camera.K)
    assert np.all(np.isfinite(res.poses))
    assert np.all(res.flags[8:11] == STATIONARY)
    assert np.all(res.flags[14:17] == NO_FEATURES)
    # a frozen camera keeps its pose exactly
    assert np.allclose(res.causal[8:11, :3, 3], res.causal[7, :3, 3])
    assert res.counts["frames_no_features"] == 3
    assert not res.valid[14:17].any() and res.valid[8:11].all()


def test_vo_on_a_recording_shorter_than_the_window(kitti_tracks):
    rec, seq = kitti_tracks
    res = run_vo(seq[:3], rec.camera.K, cfg=VOConfig(window=6))
    assert res.poses.shape == (3, 4, 4) and np.all(np.isfinite(res.poses))


def test_vo_with_a_moving_object_filling_half_the_view(kitti_tracks):
    """A textured plane slides across the left half: RANSAC/robust BA must ignore it."""
    cv2.setRNGSeed(0)
    rec, _ = kitti_tracks
    gt = to44(rec.poses())[:30]
    patch = cv2.resize(textured(200, 300, seed=5), (613, 370))
    frames = []
    for k, (_, img) in enumerate(rec.frames(range(30))):
        img = img.copy()
        shifted = np.roll(patch, 9 * k, axis=1)  # moves 9 px/frame sideways, unlike the scene
        img[:, :613] = np.repeat(shifted[:, :, None], 3, axis=2)
        frames.append(img)
    tr = KLTTracker()
    seq = [tr.step(f) for f in frames]
    res = run_vo(seq, rec.camera.K)
    ok = res.valid
    m = evaluate(res.poses[ok], gt[ok], fps=10)
    assert m.ate_sim3_m < 0.01 * m.path_length_m, m  # under 1 % of the path
    assert np.all(np.isfinite(res.poses))
    assert res.counts.get("two_motion_inits", 0) == 1
    assert (res.flags == DYNAMIC).sum() >= 10  # the moving half is detected and flagged


def test_vo_lost_then_reinitialised_keeps_going(kitti_tracks):
    cv2.setRNGSeed(0)
    rec, _ = kitti_tracks
    frames = [img for _, img in rec.frames(range(30))]
    seq_frames = frames[:12] + [np.zeros_like(frames[0])] * 2 + frames[12:]
    tr = KLTTracker()
    res = run_vo([tr.step(f) for f in seq_frames], rec.camera.K)
    assert res.counts["lost"] >= 1 and res.counts["initialisations"] >= 2
    assert (res.flags[-10:] == OK).all()
    # the two black frames themselves: no texture, flagged so, never a pose guess called ok
    assert set(res.flags[12:14].tolist()) <= {LOST, NO_FEATURES} and NO_FEATURES in res.flags[12:14]


def test_alignment_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(50, 3))
    a = 0.3
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Q = 2.5 * P @ R.T + [1, 2, 3]
    s, R2, t = umeyama(P, Q, with_scale=True)
    assert s == pytest.approx(2.5) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])
    est = np.tile(np.eye(4), (50, 1, 1))
    est[:, :3, 3] = P
    ref = est.copy()
    ref[:, :3, 3] = Q
    aligned, scale = align(est, ref, "sim3")
    assert scale == pytest.approx(2.5) and np.allclose(aligned[:, :3, 3], Q)
    m = evaluate(est, ref)
    assert m.ate_sim3_m < 1e-9 and m.ate_se3_m > 0.1


def test_kitti_pose_file_round_trip(tmp_path, kitti06):
    from autolabel.geometry import write_kitti_poses

    gt = read_kitti_poses(kitti06 / "poses.txt")
    write_kitti_poses(tmp_path / "p.txt", gt)
    assert np.allclose(read_kitti_poses(tmp_path / "p.txt"), gt, atol=1e-8)


@pytest.fixture(scope="module")
def truck_turn(tmp_path_factory):
    """Synthetic seed 1, 200 frames: sharp turns, a stop, and a textured truck turning ahead in view (frames 150-195)."""
    from pipelines.sources.synthetic import open_synthetic

    rec = open_synthetic({"seed": 1, "frames": 200}, tmp_path_factory.mktemp("sources"))
    tr = KLTTracker()
    return rec, [tr.step(img) for _, img in rec.frames()], to44(rec.ground_truth.poses())


def _vo_runs(rec, seq, gt, **changes) -> dict[str, float]:
    """Medians over 3 runs (all tracks, then 2 % of them dropped, seeds 1, 2): Sim(3) ATE (% of
    path), and how far the keyframes' causal road heights stray from the first ones (median
    |log(h / h_ref)|: the map's scale change, measured on the road)."""
    from autolabel.tracking import drop_tracks

    ate, stray = [], []
    for r in range(3):
        res = run_vo(drop_tracks(seq, 0.02, r), rec.camera.K, cfg=VOConfig(**changes), pitch_rad=rec.camera_pitch_rad)
        assert np.all(np.isfinite(res.poses)) and np.all(np.isfinite(res.causal))
        ate.append(evaluate(res.poses, gt).ate_sim3_pct)
        h = res.road_height_causal[np.isfinite(res.road_height_causal)]
        stray.append(float(np.median(np.abs(np.log(h / np.median(h[:5]))))))
    return {"ate_pct": float(np.median(ate)), "stray": float(np.median(stray))}


@pytest.fixture(scope="module")
def truck_turn_ours(truck_turn):
    return _vo_runs(*truck_turn)


# Few landmarks per window (the default until the KITTI06 runs showed 400 holding the poses
# better): there the truck's points and the scale drift weigh most, so the checks that counter
# them show their effect most clearly.
FEW_LANDMARKS = 200


@pytest.fixture(scope="module")
def truck_turn_small(truck_turn):
    return _vo_runs(*truck_turn, max_ba_landmarks=FEW_LANDMARKS)


def test_vo_keeps_a_moving_truck_out_of_its_map(truck_turn, truck_turn_ours, truck_turn_small):
    """Points on the truck triangulate consistently from two views; the three-view check and the strikes drop them."""
    # the target (<= 1 % over >= 300 frames, 3 seeds) is the benchmark's; this 200-frame
    # clip ends in the truck's turn, the hardest part. Default settings: measured 0.62 %
    # (0.68 % without the check).
    assert truck_turn_ours["ate_pct"] < 1.0, truck_turn_ours
    without = _vo_runs(*truck_turn, max_ba_landmarks=FEW_LANDMARKS, multiview_check=False, strikes=0)["ate_pct"]
    assert truck_turn_small["ate_pct"] < 0.6 * without, (truck_turn_small, without)  # measured: 2.2 % vs 4.2 %


def test_vo_holds_its_scale_by_the_road(truck_turn, truck_turn_ours, truck_turn_small):
    """With the pitch known, the window is rescaled so the camera height over the road stays put."""
    without = _vo_runs(*truck_turn, max_ba_landmarks=FEW_LANDMARKS, road_scale=False)["stray"]
    assert truck_turn_small["stray"] < 0.85 * without, (truck_turn_small, without)  # measured: 0.07 vs 0.10
    # with the default 400 landmarks the map drifts less on its own; the hold still helps
    without = _vo_runs(*truck_turn, road_scale=False)["stray"]
    assert truck_turn_ours["stray"] < without, (truck_turn_ours, without)  # measured: 0.068 vs 0.080
