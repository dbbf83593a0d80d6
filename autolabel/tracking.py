"""Shi-Tomasi corners tracked with pyramidal Lucas-Kanade (the paper's 2000 tracks).

Per frame: track the live points from the previous frame with ``calcOpticalFlowPyrLK``,
track them back, and keep a point only if the forward-backward error is below
``fb_threshold_px`` and both passes succeeded; when the live set falls below
``redetect_fraction * max_corners``, detect new Shi-Tomasi corners away from the live
points (``min_distance``), spread over a ``grid_rows x grid_cols`` grid so one textured
region cannot take every corner. Each corner keeps one integer id for as long as it is
tracked. An optional mask (e.g. bonnet or sky) excludes pixels from detection.

Output: a table with one row per (track, frame): ``track_id`` int64, ``frame`` int32,
``u``, ``v`` float32 pixels of the input frame.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackerConfig:
    # Corners kept alive per frame (the paper tracks 2000).
    max_corners: int = 2000
    # Shi-Tomasi quality relative to the best corner of the frame.
    quality_level: float = 0.01
    # Minimum distance between corners, pixels.
    min_distance: int = 7
    block_size: int = 7
    # Lucas-Kanade window (pixels) and pyramid levels.
    win_size: int = 21
    max_level: int = 3
    # Forward-backward consistency threshold, pixels.
    fb_threshold_px: float = 1.0
    # Re-detect when fewer than this fraction of max_corners are alive.
    redetect_fraction: float = 0.8
    # Detection grid (spread corners over the image).
    grid_rows: int = 4
    grid_cols: int = 8
    # Rows excluded from detection at the top / bottom, fraction of the height (sky / bonnet).
    mask_top: float = 0.0
    mask_bottom: float = 0.0

    def __post_init__(self):
        for name in ("max_corners", "min_distance", "block_size", "win_size", "grid_rows", "grid_cols"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be at least 1")
        if self.max_level < 0 or not self.fb_threshold_px > 0 or not 0 < self.quality_level < 1:
            raise ValueError(f"max_level={self.max_level} (>= 0), fb_threshold_px={self.fb_threshold_px} (> 0), "
                             f"quality_level={self.quality_level} (in (0, 1)): out of range")
        if not (0 <= self.mask_top < 1 and 0 <= self.mask_bottom < 1 and self.mask_top + self.mask_bottom < 1):
            raise ValueError(f"mask_top={self.mask_top}, mask_bottom={self.mask_bottom}: fractions of the height "
                             "that leave some rows to detect in")


def to_gray(frame: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) or grey (H, W) → grey uint8 (H, W)."""
    if frame.ndim == 2:
        return frame
    return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)


class KLTTracker:
    """Stateful tracker: feed frames in order with :meth:`step`."""

    def __init__(self, cfg: TrackerConfig = TrackerConfig(), mask: np.ndarray | None = None):
        self.cfg = cfg
        self.user_mask = mask
        self.prev: np.ndarray | None = None
        self.pts = np.zeros((0, 2), np.float32)
        self.ids = np.zeros((0,), np.int64)
        self.next_id = 0
        self.frame_index = -1
        self._lk = dict(winSize=(cfg.win_size, cfg.win_size), maxLevel=cfg.max_level,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def _detect_mask(self, shape: tuple[int, int]) -> np.ndarray:
        h, w = shape
        m = np.full((h, w), 255, np.uint8) if self.user_mask is None else self.user_mask.astype(np.uint8).copy()
        top, bot = int(self.cfg.mask_top * h), int(self.cfg.mask_bottom * h)
        if top:
            m[:top] = 0
        if bot:
            m[h - bot:] = 0
        r = max(1, self.cfg.min_distance)
        for u, v in self.pts.astype(int):
            cv2.circle(m, (int(u), int(v)), r, 0, -1)
        return m

    def _detect(self, gray: np.ndarray, n_wanted: int) -> np.ndarray:
        cfg = self.cfg
        h, w = gray.shape
        mask = self._detect_mask((h, w))
        out = []
        cells = cfg.grid_rows * cfg.grid_cols
        per_cell = max(1, int(np.ceil(n_wanted / cells)))
        for r in range(cfg.grid_rows):
            y0, y1 = r * h // cfg.grid_rows, (r + 1) * h // cfg.grid_rows
            for c in range(cfg.grid_cols):
                x0, x1 = c * w // cfg.grid_cols, (c + 1) * w // cfg.grid_cols
                sub_mask = mask[y0:y1, x0:x1]
                if not sub_mask.any():
                    continue
                pts = cv2.goodFeaturesToTrack(gray[y0:y1, x0:x1], maxCorners=per_cell,
                                              qualityLevel=cfg.quality_level, minDistance=cfg.min_distance,
                                              mask=sub_mask, blockSize=cfg.block_size)
                if pts is not None:
                    out.append(pts.reshape(-1, 2) + np.array([x0, y0], np.float32))
        if not out:
            return np.zeros((0, 2), np.float32)
        pts = np.concatenate(out).astype(np.float32)
        return pts[:n_wanted]

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track into ``frame``; returns (ids (M,) int64, points (M, 2) float32 pixels)."""
        gray = to_gray(frame)
        self.frame_index += 1
        if self.prev is not None and len(self.pts):
            if gray.shape != self.prev.shape:
                raise ValueError(f"frame {self.frame_index} is {gray.shape}, previous was {self.prev.shape}")
            p0 = self.pts.reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev, gray, p0, None, **self._lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev, p1, None, **self._lk)
            fb = np.linalg.norm((p0 - p0b).reshape(-1, 2), axis=1)
            h, w = gray.shape
            p1 = p1.reshape(-1, 2)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.cfg.fb_threshold_px)
            ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
            self.pts, self.ids = p1[ok].astype(np.float32), self.ids[ok]
        else:
            self.pts = np.zeros((0, 2), np.float32)
            self.ids = np.zeros((0,), np.int64)
        if len(self.pts) == 0 or len(self.pts) < self.cfg.redetect_fraction * self.cfg.max_corners:
            new = self._detect(gray, self.cfg.max_corners - len(self.pts))
            if len(new):
                new_ids = np.arange(self.next_id, self.next_id + len(new), dtype=np.int64)
                self.next_id += len(new)
                self.pts = np.concatenate([self.pts, new])
                self.ids = np.concatenate([self.ids, new_ids])
        self.prev = gray
        return self.ids.copy(), self.pts.copy()


def track(frames: Iterable[np.ndarray], cfg: TrackerConfig = TrackerConfig(),
          mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Track a frame sequence; returns columns ``track_id``, ``frame``, ``u``, ``v``."""
    tr = KLTTracker(cfg, mask)
    cols: dict[str, list[np.ndarray]] = {"track_id": [], "frame": [], "u": [], "v": []}
    for k, f in enumerate(frames):
        ids, pts = tr.step(f)
        cols["track_id"].append(ids)
        cols["frame"].append(np.full(len(ids), k, np.int32))
        cols["u"].append(pts[:, 0])
        cols["v"].append(pts[:, 1])
    if not cols["frame"]:
        return {"track_id": np.zeros(0, np.int64), "frame": np.zeros(0, np.int32),
                "u": np.zeros(0, np.float32), "v": np.zeros(0, np.float32)}
    return {k: np.concatenate(v) for k, v in cols.items()}


def drop_tracks(seq: list[tuple[np.ndarray, np.ndarray]], fraction: float, seed: int
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The per-frame ``(ids (M,), pts (M, 2))`` with a seeded random ``fraction`` of the track ids removed.

    Seed 0 returns the tracks unchanged. For robustness figures: a VO result that changes a
    lot when 2 % of its tracks are missing is luck, so benchmarks report the median over
    such runs (the practice of reporting the median of several runs of a SLAM system).
    """
    if seed == 0 or fraction <= 0 or not seq:
        return list(seq)
    ids = np.unique(np.concatenate([np.asarray(i) for i, _ in seq]))
    drop = np.random.default_rng(seed).choice(ids, int(round(fraction * len(ids))), replace=False)
    out = []
    for i, p in seq:
        keep = ~np.isin(i, drop)
        out.append((i[keep], p[keep]))
    return out


def draw_tracks(frame: np.ndarray, table: dict[str, np.ndarray], frame_index: int,
                tail: int = 10) -> np.ndarray:
    """Picture: the tracks alive at ``frame_index`` with their last ``tail`` positions."""
    img = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    f = table["frame"]
    sel = (f <= frame_index) & (f > frame_index - tail)
    ids_now = set(table["track_id"][f == frame_index].tolist())
    tid, u, v, ff = table["track_id"][sel], table["u"][sel], table["v"][sel], f[sel]
    order = np.lexsort((ff, tid))
    tid, u, v = tid[order], u[order], v[order]
    for k in range(1, len(tid)):
        if tid[k] == tid[k - 1] and tid[k] in ids_now:
            colour = tuple(int(c) for c in np.random.default_rng(int(tid[k])).integers(64, 256, 3))
            cv2.line(img, (int(u[k - 1]), int(v[k - 1])), (int(u[k]), int(v[k])), colour, 1, cv2.LINE_AA)
    for uu, vv in zip(table["u"][f == frame_index], table["v"][f == frame_index], strict=True):
        cv2.circle(img, (int(uu), int(vv)), 2, (0, 255, 0), -1)
    return img
