"""Depth labels: metrics on exact inputs, the base backends against rendered ground truth,
boosting, metric scale, point clouds, the ``depth`` stage and its bad-input behaviour."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from autolabel.depth import METRIC, RELATIVE_INVERSE, View, make_estimator
from autolabel.depth.base import (
    FLAG_NO_PARALLAX,
    FLAG_NO_RIGHT,
    FLAG_NO_SCALE,
    FLAG_NO_SOURCE,
    FLAG_OK,
    DepthEstimator,
    Neighbour,
    Prediction,
    resize_depth,
    scale_K,
)
from autolabel.depth.boosting import BoostConfig, boost, choose_resolutions, select_patches
from autolabel.depth.metric import fit_metric, landmark_observations, road_targets
from autolabel.depth.metrics import depth_edges, depth_metrics, edge_fscore, edge_metrics
from autolabel.depth.multiview import (
    PlaneSweep,
    klt_matches,
    refine_relative_pose,
    relative_pose,
    select_neighbours,
)
from autolabel.depth.pointcloud import backproject, semantic_occupancy, write_ply
from pipelines.contracts.errors import D3navError, MissingFileError

MOVING = (6, 7, 8)  # synthetic ground-truth classes vehicle, two_wheeler, pedestrian
WORLD = {"seed": 5, "frames": 24}  # 512x256 like the default build


# ============================================================ rendered ground truth


class _ShiftedEgo:
    """The ego track with the camera moved ``baseline`` metres along its x axis (a right camera)."""

    def __init__(self, ego, baseline: float):
        self._ego, self._b = ego, baseline

    def camera_poses(self, t_ns):
        P = self._ego.camera_poses(t_ns).copy()
        P[:, :, 3] += P[:, :, 0] * self._b
        return P

    def __getattr__(self, name):
        return getattr(self._ego, name)


class RenderedWorld:
    """Frames of a synthetic world rendered on demand, with exact depth, classes and poses,
    and an optional rectified right camera (for stereo)."""

    def __init__(self, params: dict, baseline: float | None = None):
        from pipelines.sources.synthetic import WorldConfig
        from pipelines.sources.synthetic.render import Renderer
        from pipelines.sources.synthetic.world import build_world

        self.cfg = WorldConfig.from_params(params)
        self.world = build_world(self.cfg)
        w = self.world
        self.left = Renderer(self.cfg, w.static, w.traffic, w.ego)
        self.right = None if baseline is None else Renderer(self.cfg, w.static, w.traffic, _ShiftedEgo(w.ego, baseline))
        self.baseline = baseline
        c = self.cfg
        self.K = np.array([[c.focal_x, 0, c.principal_x], [0, c.focal_y, c.principal_y], [0, 0, 1.0]])
        self.poses = w.ego.camera_poses(w.frame_times_ns)
        self.up = np.array([0.0, -np.cos(c.camera_pitch_rad), -np.sin(c.camera_pitch_rad)])
        self._cache: dict = {}

    def frame(self, i: int):
        if i not in self._cache:
            self._cache[i] = self.left.render(i, int(self.world.frame_times_ns[i]))
        return self._cache[i]

    def right_rgb(self, i: int) -> np.ndarray:
        return self.right.render(i, int(self.world.frame_times_ns[i])).rgb

    def multiview(self, k: int, targets=(-1.5, -0.7, 0.7, 1.5)) -> View:
        ids = select_neighbours(self.poses[:, :3, 3], np.ones(len(self.poses), bool), k, targets, 15, 0.3)
        nbs = tuple(Neighbour(self.frame(j).rgb, self.K, relative_pose(self.poses[k], self.poses[j]), j - k)
                    for j in ids)
        return View(self.frame(k).rgb, self.K, nbs, up=self.up, camera_height_m=self.cfg.camera_height_m,
                    frame_index=k)


def static_errors(pred: Prediction, fr, max_depth: float = 40.0) -> dict:
    size = pred.size
    gt = resize_depth(fr.depth, size)
    sem = cv2.resize(fr.semantic, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return depth_metrics(pred.values, gt, ~np.isin(sem, MOVING), max_depth=max_depth)


@pytest.fixture(scope="module")
def world() -> RenderedWorld:
    return RenderedWorld(WORLD, baseline=0.5)


# ============================================================ metrics


def test_depth_metrics_by_hand():
    gt = np.array([[2.0, 4.0], [8.0, 0.0]])
    pred = np.array([[2.5, 4.0], [4.0, 3.0]])  # last pixel has no ground truth
    m = depth_metrics(pred, gt)
    assert m["n"] == 3 and m["coverage"] == 1.0
    assert m["abs_rel"] == pytest.approx((0.25 + 0 + 0.5) / 3)
    assert m["sq_rel"] == pytest.approx((0.25 / 2 + 0 + 16 / 8) / 3)
    assert m["rmse"] == pytest.approx(np.sqrt((0.25 + 0 + 16) / 3))
    assert m["rmse_log"] == pytest.approx(np.sqrt((np.log(1.25) ** 2 + np.log(0.5) ** 2) / 3))
    # ratios 1.25 (not < 1.25), 1.0, 2.0 (not < 1.25^3 = 1.95)
    assert (m["delta1"], m["delta2"], m["delta3"]) == pytest.approx((1 / 3, 2 / 3, 2 / 3))
    scaled = depth_metrics(gt * 0.5, gt, median_scaling=True)
    assert scaled["abs_rel"] == pytest.approx(0) and scaled["scale"] == pytest.approx(2.0)
    # coverage counts the ground-truth pixels the prediction leaves out
    assert depth_metrics(np.where(gt == 8, 0, pred), gt)["coverage"] == pytest.approx(2 / 3)


def test_depth_edges_steps_not_ramps():
    v = np.arange(128, dtype=np.float64)[:, None] * np.ones((1, 64))
    road = 1.5 * 128 / np.maximum(v - 40, 0.5)  # a flat road: steep log-depth ramp near the horizon
    road[:42] = 0
    edges = depth_edges(road, ratio=1.25)
    assert not edges[60:].any()  # the ramp's jumps grow smoothly: no step
    box = np.full((64, 64), 20.0)
    box[20:40, 10:30] = 8.0  # an object 8 m in front of a wall at 20 m
    e = depth_edges(box)
    assert e[20:40, 10].all() and e[20, 10:30].all() and not e[30, 30]  # the near side is the edge
    assert e.sum() == 2 * 20 + 2 * 18
    f = edge_fscore(e, e)
    assert f["f"] == 1.0
    shifted = np.roll(e, 4, axis=1)
    assert edge_fscore(shifted, e, tol_px=2)["recall"] < 0.6 and edge_fscore(shifted, e, tol_px=5)["f"] > 0.99


# ============================================================ base contracts


def test_prediction_never_keeps_nan_or_negative():
    vals = np.array([[1.0, np.nan], [-2.0, np.inf]], np.float32)
    p = Prediction(vals, METRIC, np.ones((2, 2), bool), np.full((2, 2), 0.9, np.float32), np.eye(3))
    assert p.valid.tolist() == [[True, False], [False, False]]
    assert p.values[0, 0] == 1.0 and (p.values[~p.valid] == 0).all() and (p.confidence[~p.valid] == 0).all()
    with pytest.raises(ValueError):
        Prediction(vals, "disparity", p.valid, p.confidence, np.eye(3))


def test_resize_depth_never_mixes_invalid():
    d = np.zeros((8, 8), np.float32)
    d[:, 4:] = 10.0
    # the invalid (0) left half stays invalid and the right half keeps its value: no 5 m
    # average at the boundary, in either direction
    small = resize_depth(d, (4, 4))
    assert np.array_equal(small, np.tile([0.0, 0.0, 10.0, 10.0], (4, 1)))
    big = resize_depth(d, (16, 16))
    assert np.array_equal(big, np.tile(np.r_[np.zeros(8), np.full(8, 10.0)], (16, 1)))


def test_to_grid_maps_between_crops():
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 31.5], [0, 0, 1]])
    u = np.arange(128)[None, :] * np.ones((64, 1))
    p = Prediction((u + 1).astype(np.float32), METRIC, np.ones((64, 128), bool), np.ones((64, 128), np.float32), K)
    K2 = scale_K(K, 0.5, 0.5)
    K2[0, 2] -= 8  # half size, cropped 8 columns
    q = p.to_grid(K2, (32, 48))
    cols = q.values[10]
    # grid pixel x sits at source column 16.5 + 2x (pixel centres), which holds value 17.5 + 2x
    assert np.allclose(cols, 17.5 + 2 * np.arange(48), atol=0.05)


# ============================================================ multiview


def test_multiview_metric_depth_with_exact_poses(world):
    est = PlaneSweep()
    errs = []
    for k in (8, 14):
        pred = est.estimate(world.multiview(k), (128, 256))
        assert pred.flag == FLAG_OK and pred.kind == METRIC
        assert np.isfinite(pred.values).all() and (pred.values >= 0).all()
        assert (pred.values[pred.valid] > 0).all() and (pred.values[~pred.valid] == 0).all()
        errs.append(static_errors(pred, world.frame(k)))
    assert np.mean([e["abs_rel"] for e in errs]) < 0.15
    assert np.mean([e["delta1"] for e in errs]) > 0.8
    assert np.mean([e["coverage"] for e in errs]) > 0.5


def test_multiview_no_parallax_is_flagged(world):
    k = 10
    fr = world.frame(k)
    same = tuple(Neighbour(world.frame(j).rgb, world.K, np.eye(4), j - k) for j in (k - 1, k + 1))
    pred = PlaneSweep().estimate(View(fr.rgb, world.K, same), (64, 128))
    assert pred.flag == FLAG_NO_PARALLAX and not pred.valid.any() and (pred.values == 0).all()
    # a stopped ego also has no neighbour to choose
    pos = np.zeros((20, 3))
    assert select_neighbours(pos, np.ones(20, bool), 10, (-1.5, 1.5), 15, 0.3) == []


def test_pose_refinement_recovers_a_rotation_error(world):
    k, j = 12, 9
    T = relative_pose(world.poses[k], world.poses[j])
    R_err = cv2.Rodrigues(np.radians([0.6, -0.8, 0.3]))[0]
    bad = T.copy()
    bad[:3, :3] = R_err @ T[:3, :3]
    # at the processing resolution, where the estimator refines
    g = [cv2.cvtColor(cv2.resize(world.frame(i).rgb, (256, 128), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
         for i in (k, j)]
    K = scale_K(world.K, 0.5, 0.5)
    a, b = klt_matches(g[0], g[1])
    fixed, rep = refine_relative_pose(bad, K, K, a, b)
    ang = lambda A: np.degrees(np.linalg.norm(cv2.Rodrigues(A[:3, :3] @ T[:3, :3].T)[0]))  # noqa: E731
    assert rep["refined"] and ang(bad) > 1.0 and ang(fixed) < 0.35
    assert np.allclose(fixed[:3, 3], T[:3, 3])  # the metric translation is kept


# ============================================================ stereo and source depth


def test_sgbm_metric_depth_on_a_rendered_pair(world):
    k = 10
    fr = world.frame(k)
    view = View(fr.rgb, world.K, right=world.right_rgb(k), baseline_m=world.baseline)
    pred = make_estimator("sgbm").estimate(view, (128, 256))
    e = static_errors(pred, fr, max_depth=30)  # 0.5 m baseline at 128x256: 2 px of disparity at 30 m
    assert pred.flag == FLAG_OK and e["abs_rel"] < 0.12 and e["delta1"] > 0.88 and e["coverage"] > 0.4


def test_sgbm_missing_or_wrong_right_image_is_flagged(world):
    fr = world.frame(3)
    est = make_estimator("sgbm")
    p = est.estimate(View(fr.rgb, world.K, baseline_m=0.5), (64, 128))
    assert p.flag == FLAG_NO_RIGHT and not p.valid.any()
    p = est.estimate(View(fr.rgb, world.K, right=fr.rgb[:, :100], baseline_m=0.5), (64, 128))
    assert p.flag == FLAG_NO_RIGHT and not p.valid.any()


def test_source_depth_resampled_and_sanitised(world):
    fr = world.frame(4)
    d = fr.depth.copy()
    d[:8, :8] = np.nan  # the footprints of output pixels (0, 0), (0, 1), (1, 0), (1, 1)
    d[8:16, :8] = -3.0
    p = make_estimator("source").estimate(View(fr.rgb, world.K, depth=d), (64, 128))
    assert p.flag == FLAG_OK and np.isfinite(p.values).all() and (p.values >= 0).all()
    assert not p.valid[:4, :2].any()
    g = resize_depth(np.where(np.isfinite(d) & (d > 0), d, 0), (64, 128))
    assert np.allclose(p.values, g)
    q = make_estimator("source").estimate(View(fr.rgb, world.K), (64, 128))
    assert q.flag == FLAG_NO_SOURCE and not q.valid.any()


# ============================================================ metric scale


def test_fit_metric_inverse_depth_with_outliers(world):
    fr = world.frame(6)
    gt = resize_depth(fr.depth, (64, 128))
    K = scale_K(world.K, 0.5, 0.5)
    ok = gt > 0
    rel = np.where(ok, 3.0 / np.where(ok, gt, 1) + 0.2, 0)  # inverse depth, unknown scale and shift
    pred = Prediction(rel, RELATIVE_INVERSE, ok, ok.astype(np.float32), K)
    rng = np.random.default_rng(0)
    vv, uu = np.nonzero(ok)
    pick = rng.choice(len(vv), 300, replace=False)
    uv = np.stack([uu[pick], vv[pick]], 1).astype(np.float64)
    z = gt[vv[pick], uu[pick]].astype(np.float64)
    z[:60] *= rng.uniform(2, 5, 60)  # 20 % outliers (moving objects, bad tracks)
    out, fit = fit_metric(pred, uv, z, "landmarks", rng)
    assert fit.ok and out.kind == METRIC and out.flag == FLAG_OK
    assert depth_metrics(out.values, gt)["abs_rel"] < 0.01
    few, fit2 = fit_metric(pred, uv[:5], z[:5], "landmarks", rng)
    assert not fit2.ok and few.flag == FLAG_NO_SCALE and not few.valid.any()


def test_road_targets_match_rendered_road(world):
    fr = world.frame(2)
    uv, z = road_targets(world.K, (256, 512), world.cfg.camera_pitch_rad, world.cfg.camera_height_m)
    sem = fr.semantic[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    road = sem == 1
    assert road.sum() > 100
    gt = fr.depth[uv[road, 1].astype(int), uv[road, 0].astype(int)]
    assert np.median(np.abs(z[road] / gt - 1)) < 0.01


def test_landmark_observations_project_into_the_frame():
    T = np.eye(4)
    T[:3, 3] = [0, 0, -2.0]  # camera 2 units behind the origin
    ids = np.array([5, 7, 9])
    xyz = np.array([[0, 0, 3.0], [1, 0, 8.0], [0, 0, -5.0]])
    uv, z = landmark_observations(0, np.array([7, 5, 9, 5]), np.array([0, 0, 0, 1]),
                                  np.array([[1, 2], [3, 4], [5, 6], [7, 8]], float), ids, xyz, T, vo_scale=2.0)
    assert np.allclose(z, [20.0, 10.0]) and np.allclose(uv, [[1, 2], [3, 4]])  # the point behind is dropped


# ============================================================ boosting


class NoisyOracle(DepthEstimator):
    """Ground truth seen through a resolution trade-off, like a monocular network: low
    resolutions are smooth and exact on average, high ones sharp but noisy where the
    image has no texture. Relative inverse depth, so boosting must align the inputs."""

    name = "oracle"
    kind = RELATIVE_INVERSE
    receptive_field_px = 24

    def __init__(self, depth: np.ndarray, K: np.ndarray):
        super().__init__()
        self.depth, self.K0 = depth, K  # depth of the full view image and its intrinsics

    def estimate(self, view: View, size):
        x0 = int(round(self.K0[0, 2] - view.K[0, 2]))  # views are crops of the full image
        y0 = int(round(self.K0[1, 2] - view.K[1, 2]))
        h0, w0 = view.size
        d = resize_depth(self.depth[y0:y0 + h0, x0:x0 + w0], size)
        rng = np.random.default_rng(size[0] * 1000 + x0 + y0)
        detail = size[0] / 256
        m = (d > 0).astype(np.float32)  # a network's output is soft at its own pixel scale
        blur = cv2.GaussianBlur(d * m, (0, 0), 1.0) / np.maximum(cv2.GaussianBlur(m, (0, 0), 1.0), 1e-3)
        z = np.where(d > 0, blur, 0)
        z = z * np.exp(rng.normal(0, 0.12 * detail, size))  # and noisier the finer it looks
        ok = z > 0
        inv = np.where(ok, 2.0 / np.where(ok, z, 1), 0).astype(np.float32)
        return Prediction(inv, RELATIVE_INVERSE, ok, np.full(size, 0.8, np.float32), view.resized(size).K)


def test_boosting_beats_its_inputs_on_edges_without_losing_accuracy(world):
    """Over eight frames spread over the clip: boosted edges >= 1.1x the better input's,
    AbsRel within 3 % of the better input's. One frame's AbsRel ratio moves by several per
    cent with its content (0.96-1.07 here), so three frames were too few: with the 1.3.0
    world's traffic, frames 4, 12, 20 averaged 1.044; these eight average 1.015."""
    scores: dict[str, list[tuple[float, float]]] = {"low": [], "high": [], "merged": []}
    for index in range(1, WORLD["frames"], 3):
        fr = world.frame(index)
        img, gt, K = fr.rgb, fr.depth, world.K  # 512x256
        est = NoisyOracle(gt, K)
        view = View(img, K)
        low, high = choose_resolutions(img, est.receptive_field_px, BoostConfig())
        assert low[0] < high[0] <= 256 and low[1] == 2 * low[0]
        res = boost(est, view, cfg=BoostConfig(max_patches=2))
        assert res.merged.kind == RELATIVE_INVERSE and res.merged.size == res.high.size
        gt_o = resize_depth(gt, res.merged.size)
        common = res.low.valid & res.high.valid & res.merged.valid
        for name, p in (("low", res.low), ("high", res.high), ("merged", res.merged)):
            d = p.depth()
            scores[name].append((depth_metrics(d, gt_o, common, median_scaling=True)["abs_rel"],
                                 edge_metrics(d * np.median(gt_o[common]) / np.median(d[common]), gt_o,
                                              40)["f"]))
    mean = {k: np.mean(v, axis=0) for k, v in scores.items()}
    best_a = min(mean["low"][0], mean["high"][0])
    best_f = max(mean["low"][1], mean["high"][1])
    assert mean["merged"][1] >= 1.1 * best_f, scores
    assert mean["merged"][0] <= 1.03 * best_a, scores


def test_patch_selection_prefers_dense_edges():
    e = np.zeros((64, 256), bool)
    e[10:50:3, 180:240] = True  # texture on the right only
    patches = select_patches(e, 32, 1.2, 3)
    assert patches and all(x0 >= 140 for x0, _, _, _ in patches)
    assert select_patches(np.zeros((64, 64), bool), 32, 1.2, 3) == []


# ============================================================ transformers backend


def _tiny_depth_anything(folder: Path) -> str:
    torch = pytest.importorskip("torch")
    tf = pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    torch.manual_seed(0)
    bb = tf.Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=37,
                         patch_size=14, image_size=28, out_features=["stage1", "stage2"], reshape_hidden_states=False)
    cfg = tf.DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[16, 32], fusion_hidden_size=16,
                                 head_hidden_size=8, reassemble_hidden_size=32, patch_size=14,
                                 reassemble_factors=[2, 1])
    model = tf.DepthAnythingForDepthEstimation(cfg).eval()
    with torch.no_grad():
        model.head.conv3.bias.fill_(1.0)  # positive output everywhere (random weights give ~0)
    tf.utils.logging.disable_progress_bar()
    model.save_pretrained(folder)
    return hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()


def test_transformers_backend_random_small_config(tmp_path, world):
    pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    from autolabel.depth.transformers_backend import weights_sha256

    folder = tmp_path / "da"
    sha = _tiny_depth_anything(folder)
    assert weights_sha256(folder) == sha
    est = make_estimator("transformers", path=folder, sha256=sha)
    assert est.kind == RELATIVE_INVERSE and est.models == {"depth_anything:da": sha}
    fr = world.frame(5)
    pred = est.estimate(View(fr.rgb, world.K), (64, 128))
    assert pred.size == (64, 128) and pred.kind == RELATIVE_INVERSE and pred.valid.all()
    assert est._input_size((64, 128)) == (70, 126)  # multiples of the 14-pixel patch grid
    # random weights bear no relation to the road: the fit refuses (flagged, no pixel valid)
    # instead of guessing a scale
    uv, z = road_targets(pred.K, pred.size, world.cfg.camera_pitch_rad, world.cfg.camera_height_m)
    out, fit = fit_metric(pred, uv, z, "road")
    assert not fit.ok and out.kind == METRIC and not out.valid.any() and out.flag == FLAG_NO_SCALE


def test_transformers_backend_output_is_made_metric_by_the_road(tmp_path, world):
    """The backend's pre/post-processing (patch-grid input size, bicubic resize back) with a
    network that answers the true inverse depth at its input size (x 0.37 + 0.05: a relative
    model's unknown scale and shift): the road fit must recover metric depth."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    import cv2

    folder = tmp_path / "da"
    sha = _tiny_depth_anything(folder)
    est = make_estimator("transformers", path=folder, sha256=sha)
    fr = world.frame(5)
    size = (64, 128)

    class TrueInverseDepth(torch.nn.Module):
        def forward(self, pixel_values):
            h, w = pixel_values.shape[-2:]
            d = cv2.resize(fr.depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            inv = np.where(d > 0, 1.0 / np.maximum(d, 1e-3), 0.0) * 0.37 + 0.05
            return types.SimpleNamespace(predicted_depth=torch.from_numpy(inv.astype(np.float32))[None])

    est.model = TrueInverseDepth()
    pred = est.estimate(View(fr.rgb, world.K), size)
    assert pred.kind == RELATIVE_INVERSE and pred.size == size
    uv, z = road_targets(pred.K, pred.size, world.cfg.camera_pitch_rad, world.cfg.camera_height_m)
    out, fit = fit_metric(pred, uv, z, "road")
    assert fit.ok and out.kind == METRIC and out.valid.mean() > 0.5
    # inverse depth = (relative - 0.05) / 0.37: the fit finds that scale and shift
    assert fit.scale == pytest.approx(1 / 0.37, rel=0.03) and fit.shift == pytest.approx(-0.05 / 0.37, abs=0.01)
    gt = resize_depth(fr.depth, size)
    v = out.valid & (gt > 0) & (gt < 30)
    rel = np.abs(out.values[v] - gt[v]) / gt[v]
    # resampling blurs the depth edges (the tails); the surfaces come back within a few %
    assert v.mean() > 0.5 and np.median(rel) < 0.05 and np.mean(rel < 0.25) > 0.9


def test_transformers_backend_from_the_hub_cache_at_a_pinned_revision(tmp_path, monkeypatch):
    """depth.transformers_repo + _revision: huggingface_hub's cache layout (written here, so
    no network), the weights still checked by sha256; offline and absent, the message says
    what to fetch; a branch name is refused."""
    pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    import huggingface_hub

    from autolabel.depth.transformers_backend import DepthCheckpointError, hub_snapshot
    from pipelines.stages.depth import DepthConfig, _estimator

    rev = "0123456789abcdef0123456789abcdef01234567"
    cache = tmp_path / "hf"
    snap = cache / "models--someone--tiny-depth" / "snapshots" / rev
    sha = _tiny_depth_anything(snap)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    assert hub_snapshot("someone/tiny-depth", rev) == snap
    est = _estimator(DepthConfig(backend="transformers", transformers_repo="someone/tiny-depth",
                                 transformers_revision=rev, transformers_sha256=sha))
    assert est.models == {f"depth_anything:{rev}": sha}
    with pytest.raises(DepthCheckpointError, match="weights sha256 is .* expected 000"):
        _estimator(DepthConfig(backend="transformers", transformers_repo="someone/tiny-depth",
                               transformers_revision=rev, transformers_sha256="0" * 64))
    with pytest.raises(MissingFileError, match="models--someone--absent/snapshots/" + rev + ".*huggingface-cli download "
                                               "someone/absent --revision " + rev):
        hub_snapshot("someone/absent", rev)
    with pytest.raises(DepthCheckpointError, match="expected the 40-hex commit"):
        hub_snapshot("someone/tiny-depth", "main")
    with pytest.raises(D3navError, match="transformers_path and depth.transformers_repo both set"):
        _estimator(DepthConfig(backend="transformers", transformers_repo="someone/tiny-depth",
                               transformers_revision=rev, transformers_path=str(snap)))


def test_transformers_backend_refuses_bad_checkpoints(tmp_path):
    pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    from autolabel.depth.transformers_backend import DepthCheckpointError

    folder = tmp_path / "da"
    sha = _tiny_depth_anything(folder)
    with pytest.raises(DepthCheckpointError, match="does not exist"):
        make_estimator("transformers", path=tmp_path / "nowhere", sha256=sha)
    with pytest.raises(DepthCheckpointError, match=f"weights sha256 is {sha}, expected"):
        make_estimator("transformers", path=folder, sha256="0" * 64)
    with pytest.raises(DepthCheckpointError, match=f"their sha256 is {sha}"):
        make_estimator("transformers", path=folder, sha256=None)
    cfg = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**cfg, "model_type": "bert"}))
    with pytest.raises(DepthCheckpointError, match="not a supported depth architecture"):
        make_estimator("transformers", path=folder, sha256=sha)
    # a DPT config in front of Depth-Anything weights: every key mismatches
    (folder / "config.json").write_text(json.dumps({"model_type": "dpt", "hidden_size": 32, "num_hidden_layers": 2,
                                                     "num_attention_heads": 2, "intermediate_size": 37,
                                                     "neck_hidden_sizes": [16, 32], "backbone_out_indices": [0, 1],
                                                     "reassemble_factors": [2, 1], "fusion_hidden_size": 16}))
    with pytest.raises(DepthCheckpointError, match="wrong architecture"):
        make_estimator("transformers", path=folder, sha256=sha)


# ============================================================ point clouds


def test_backproject_and_occupancy(tmp_path):
    from autolabel.scale import body_from_camera

    K = np.array([[64.0, 0, 63.5], [0, 64.0, 31.5], [0, 0, 1]])
    h, pitch = 1.5, 0.0
    v = np.arange(64, dtype=np.float64)[:, None] * np.ones((1, 128))
    depth = np.where(v > 33, h * 64 / np.maximum(v - 31.5, 1e-6), 0).astype(np.float32)  # a flat road
    sem = np.where(v > 33, 1, 9).astype(np.uint8)
    rgb = np.full((64, 128, 3), 128, np.uint8)
    pc = backproject(depth, K, rgb, sem, body_from_camera(h, pitch), max_depth=40)
    assert np.abs(pc["points"][:, 2]).max() < 1e-6  # on the road plane, z = 0 in the body frame
    assert pc["points"][:, 0].min() > 0 and (pc["classes"] == 1).all()
    path = write_ply(tmp_path / "c.ply", pc["points"], pc["colors"])
    import open3d as o3d

    back = o3d.io.read_point_cloud(str(path))
    assert len(back.points) == len(pc["points"])
    grid = semantic_occupancy(pc["points"], pc["classes"], voxel_m=0.5, z_range=(-0.25, 2.25))
    centres, cls = grid.centres()
    assert len(centres) > 10 and (cls == 1).all() and np.all(np.abs(centres[:, 2]) <= 0.25)


# ============================================================ the stage


def _stage_pipeline():
    from pipelines.engine import Pipeline
    from pipelines.stages import default_stages
    from pipelines.stages.depth import Depth

    stages = [s for s in default_stages() if s.name in ("ingest", "tracks", "vo", "pose_graph")]
    return Pipeline(stages + [Depth()])


def _stage_config(workdir: Path, overrides=()):
    from pipelines.config import load_config

    spec = "synthetic:" + ",".join(f"{k}={v}" for k, v in WORLD.items())
    rid = f"synth-s{WORLD['seed']:04d}"
    base = [f"build.workdir={workdir}", "build.workers=1", f"recordings={json.dumps([spec])}",
            f"splits.train={json.dumps([rid])}", "splits.required=[]"]
    return load_config(None, base + list(overrides), _stage_pipeline().config_classes())


@pytest.fixture(scope="module")
def stage_build(tmp_path_factory):
    from pipelines.runner import build

    wd = tmp_path_factory.mktemp("depth_stage")
    report = build(_stage_pipeline(), _stage_config(wd, ["depth.preview_every=10"]), base_dir=wd)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    return wd, report


def test_stage_outputs(stage_build):
    import pyarrow.parquet as pq

    wd, report = stage_build
    rid = f"synth-s{WORLD['seed']:04d}"
    out = report.output_dir("depth", rid) / "depth"
    d = np.load(out / "depth_128x256.npy")
    c = np.load(out / "confidence_128x256.npy")
    n = WORLD["frames"]
    assert d.dtype == np.float16 and d.shape == (n, 128, 256) and c.dtype == np.float16 and c.shape == d.shape
    assert np.isfinite(d).all() and (d >= 0).all() and ((c >= 0) & (c <= 1)).all() and (c[d == 0] == 0).all()
    fr = pq.read_table(out / "frames.parquet").to_pandas()
    assert len(fr) == n and set(fr.columns) >= {"frame_index", "flag", "flag_name", "valid_fraction", "neighbours"}
    assert (d[fr.flag.to_numpy() != 0] == 0).all()
    ok = fr.flag.to_numpy() == 0
    assert ok.sum() >= n // 2
    png = cv2.imread(str(out / "png" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (128, 256)
    assert (out / "preview" / "000010.png").is_file()
    info = json.loads((out / "info.json").read_text())
    assert info["backend"] == "multiview" and info["frames"] == "frames_128x256"
    # against the recording's ground truth: the same metric bar as the benchmark, a short clip
    from autolabel.depth.metrics import evaluate_recording
    from pipelines.sources.spec import open_recording, parse_spec

    entry = report.registry.get(rid)
    rec = open_recording(dataclasses.replace(parse_spec(entry.spec), id=rid), base_dir=wd,
                         cache_dir=Path(report.config.build.workdir) / "sources")
    ev = evaluate_recording(out, report.output_dir("ingest", rid) / "frames", rec)
    assert ev["static"]["abs_rel"] < 0.2 and ev["static"]["delta1"] > 0.75 and ev["static"]["coverage"] > 0.4
    res = [o for o in report.outcomes if o.task.stage == "depth"][0].result
    assert res.provenance["depth"].startswith("multiview") and res.counts["frames"] == n


def test_stage_is_deterministic(stage_build):
    from pipelines.runner import build

    wd, report = stage_build
    rid = f"synth-s{WORLD['seed']:04d}"
    first = (report.output_dir("depth", rid) / "depth" / "depth_128x256.npy").read_bytes()
    again = build(_stage_pipeline(), _stage_config(wd, ["depth.preview_every=10"]), base_dir=wd, force=("depth",))
    assert again.ok
    assert (again.output_dir("depth", rid) / "depth" / "depth_128x256.npy").read_bytes() == first


def test_stage_source_backend_and_bad_backends(stage_build):
    from pipelines.runner import build

    wd, _ = stage_build
    rid = f"synth-s{WORLD['seed']:04d}"
    rep = build(_stage_pipeline(), _stage_config(wd, ["depth.backend=source"]), base_dir=wd)
    assert rep.ok
    d = np.load(rep.output_dir("depth", rid) / "depth" / "depth_128x256.npy").astype(np.float32)
    assert (d > 0).mean() > 0.7 and np.isfinite(d).all()
    with pytest.raises(D3navError, match="needs a stereo recording"):
        build(_stage_pipeline(), _stage_config(wd, ["depth.backend=sgbm"]), base_dir=wd)
    with pytest.raises(D3navError, match="transformers_path"):
        build(_stage_pipeline(), _stage_config(wd, ["depth.backend=transformers"]), base_dir=wd)


def _kitti_stereo(root: Path, world: RenderedWorld, n: int) -> Path:
    """A KITTI-layout stereo sequence (image_0 / image_1, calib, times, poses) from the rendered world."""
    from autolabel.geometry import write_kitti_poses

    for cam in ("image_0", "image_1"):
        (root / cam).mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "image_0" / f"{i:06d}.png"), world.frame(i).rgb[:, :, ::-1])
        cv2.imwrite(str(root / "image_1" / f"{i:06d}.png"), world.right_rgb(i)[:, :, ::-1])
    K = world.K
    P0 = np.c_[K, np.zeros(3)]
    P1 = np.c_[K, [-K[0, 0] * world.baseline, 0, 0]]
    (root / "calib.txt").write_text("".join(f"{name}: " + " ".join(f"{x:.6e}" for x in P.ravel()) + "\n"
                                            for name, P in (("P0", P0), ("P1", P1))))
    (root / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    write_kitti_poses(root / "poses.txt", world.poses[:n])
    return root


def test_stage_sgbm_on_stereo_with_a_broken_right_frame(world, tmp_path):
    from pipelines.config import load_config
    from pipelines.contracts.errors import CorruptFileError
    from pipelines.runner import build
    from pipelines.sources.kitti import KittiRecording

    n = 10
    root = _kitti_stereo(tmp_path / "seq", world, n)
    broken = root / "image_1" / "000004.png"
    broken.write_bytes(broken.read_bytes()[:200])  # header intact, pixels cut off
    wd = tmp_path / "w"
    cfg = load_config(None, [f"build.workdir={wd}", "build.workers=1", f"recordings={json.dumps([f'kitti:{root}'])}",
                             "splits.train=[seq]", "splits.required=[]", "depth.backend=sgbm"],
                      _stage_pipeline().config_classes())
    report = build(_stage_pipeline(), cfg, base_dir=tmp_path)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    import pyarrow.parquet as pq

    out = report.output_dir("depth", "seq") / "depth"
    flags = pq.read_table(out / "frames.parquet").column("flag_name").to_pylist()
    d = np.load(out / "depth_128x256.npy").astype(np.float32)
    assert flags[4] == "no_right_image" and (d[4] == 0).all()
    assert all(f == "ok" for i, f in enumerate(flags) if i != 4)
    gt = resize_depth(world.frame(2).depth, (128, 256))
    m = depth_metrics(d[2], gt, max_depth=30)
    assert m["abs_rel"] < 0.15 and m["coverage"] > 0.4
    # a right image missing altogether is refused when the recording is opened, naming the folder
    (root / "image_1" / "000007.png").unlink()
    with pytest.raises(CorruptFileError, match="image_1"):
        KittiRecording(root)


def test_stage_transformers_backend_refuses_unscalable_frames(stage_build, tmp_path):
    """The stage with the transformers backend end to end (config keys, checkpoint hash,
    provenance); its random-weight network cannot be fitted to the road, and the frames must
    say so. (The metric fit of a fittable output: the backend test above.)"""
    pytest.importorskip("transformers", reason="transformers is not installed (the 'transformers' extra)")
    import pyarrow.parquet as pq

    from pipelines.runner import build

    wd, _ = stage_build
    folder = tmp_path / "da"
    sha = _tiny_depth_anything(folder)
    rid = f"synth-s{WORLD['seed']:04d}"
    for scale in ("road",):
        rep = build(_stage_pipeline(), _stage_config(wd, ["depth.backend=transformers", f"depth.transformers_path={folder}",
                                                          f"depth.transformers_sha256={sha}", f"depth.scale={scale}"]),
                    base_dir=wd)
        assert rep.ok, [(o.task.label, o.error) for o in rep.outcomes if o.status == "failed"]
        out = rep.output_dir("depth", rid) / "depth"
        d = np.load(out / "depth_128x256.npy").astype(np.float32)
        fr = pq.read_table(out / "frames.parquet").to_pandas()
        assert np.isfinite(d).all() and (d >= 0).all()
        ok = fr.flag.to_numpy() == 0
        # random weights bear no relation to the road, so the robust fit refuses the frames:
        # they are flagged and written as 0, never given a guessed scale
        assert (~ok).mean() >= 0.5 and set(fr.flag_name[~ok]) == {"no_scale"} and (d[~ok] == 0).all()
        assert set(fr.scale_source[ok]) <= {scale} and set(fr.scale_source[~ok]) == {"none"}
        res = [o for o in rep.outcomes if o.task.stage == "depth"][0].result
        assert res.models == {"depth_anything:da": sha} and "transformers" in res.provenance["depth"]


def test_export_frame_cloud_and_occupancy(stage_build, tmp_path):
    import open3d as o3d

    from autolabel.depth.pointcloud import export_frame
    from autolabel.frames import CropPlan, apply_crop_nearest

    wd, report = stage_build
    rid = f"synth-s{WORLD['seed']:04d}"
    frames_dir = report.output_dir("ingest", rid) / "frames"
    depth_dir = report.output_dir("depth", rid) / "depth"
    # a segmentation output made of the ground truth (the segmentation stage's layout)
    entry = report.registry.get(rid)
    from pipelines.sources.spec import open_recording, parse_spec

    rec = open_recording(dataclasses.replace(parse_spec(entry.spec), id=rid), base_dir=wd,
                         cache_dir=Path(report.config.build.workdir) / "sources")
    plan = CropPlan(**json.loads((frames_dir / "camera.json").read_text())["crop_plan"])
    seg = tmp_path / "segmentation"
    seg.mkdir()
    np.save(seg / "semantic_128x256.npy",
            np.stack([apply_crop_nearest(rec.ground_truth.semantic(i), plan) for i in range(WORLD["frames"])]))
    out = export_frame(depth_dir, frames_dir, 12, tmp_path / "out", segmentation_dir=seg)
    assert set(out) == {"cloud", "occupancy_ply", "occupancy_npz", "occupancy_png"}
    cloud = o3d.io.read_point_cloud(str(out["cloud"]))
    d = np.load(depth_dir / "depth_128x256.npy")[12].astype(np.float32)
    assert len(cloud.points) == int(((d > 0) & (d <= 40)).sum())
    pts = np.asarray(cloud.points)
    assert np.median(pts[:, 0]) > 0 and np.percentile(np.abs(pts[:, 2]), 10) < 0.3  # body frame: ahead, road at z=0
    occ = np.load(out["occupancy_npz"])
    labels = occ["labels"]
    assert labels.dtype == np.uint8 and set(np.unique(labels)) - {255} <= set(range(10)) and (labels == 1).any()


def test_depth_commands_find_the_run_after_a_partial_build(stage_build, tmp_path):
    """eval-depth / depth-cloud read the build manifests: a later build of only some stages
    (its manifest.json has no depth stage) must not hide the depth run still in the cache."""
    from typer.testing import CliRunner

    from pipelines.cli import app
    from pipelines.runner import build

    wd, report = stage_build
    rid = f"synth-s{WORLD['seed']:04d}"
    work = str(report.config.build.workdir)
    # the module's build again (cached: other tests built other depth backends here since),
    # then one of the ingest stage only
    assert build(_stage_pipeline(), _stage_config(wd, ["depth.preview_every=10"]), base_dir=wd).ok
    assert build(_stage_pipeline(), _stage_config(wd, ["depth.preview_every=10"]), base_dir=wd, only=["ingest"]).ok
    r = CliRunner().invoke(app, ["eval-depth", rid, "--workdir", work])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["all"]["abs_rel"] > 0 and res["labels"]["backend"] == "multiview"
    r = CliRunner().invoke(app, ["depth-cloud", rid, "--frame", "3", "--out", str(tmp_path / "c"), "--workdir", work])
    assert r.exit_code == 0 and (tmp_path / "c").is_dir(), r.output
    # bad values: one line naming what was expected, no traceback
    r = CliRunner().invoke(app, ["depth-cloud", rid, "--frame", "9999", "--out", str(tmp_path / "d"), "--workdir", work])
    assert r.exit_code == 2 and "frame 9999 out of range" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["eval-depth", rid, "--workdir", work, "--max-depth", "-5"])
    assert r.exit_code == 2 and "--max-depth -5.0: expected a positive depth" in r.output
    r = CliRunner().invoke(app, ["eval-depth", "nosuch", "--workdir", work])
    assert r.exit_code == 2 and "no finished 'depth' run for recording 'nosuch'" in r.output
