"""3-D pictures of a frame: coloured point clouds and semantic occupancy grids (paper, Figure 5).

- :func:`backproject`: depth (H, W) metres + intrinsics → (M, 3) points in the camera
  frame (OpenCV axes), optionally moved to the ego body frame (x forward, y left, z up,
  origin on the road below the camera; :func:`autolabel.scale.body_from_camera`) or any
  frame given by a 4x4 transform, with the pixels' colours and class ids;
- :func:`write_ply`: points (+ colours) to a PLY file through open3d;
- :func:`semantic_occupancy`: the points of a frame voxelised on a body-frame grid, each
  voxel labelled with the majority class of its points (:data:`EMPTY` where none);
- :func:`occupancy_points`: the occupied voxels' centres and class colours (to write as
  PLY) and :func:`occupancy_picture`: a bird's-eye / 3-D matplotlib picture of the grid;
- :func:`export_frame`: the CLI hook — reads a ``depth`` stage output (plus ``frames``
  and, when given, ``segmentation``) and writes ``<frame>_cloud.ply``,
  ``<frame>_occupancy.ply``, ``<frame>_occupancy.npz`` and ``<frame>_occupancy.png``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EMPTY = 255  # class id of an empty voxel


def backproject(depth: np.ndarray, K: np.ndarray, rgb: np.ndarray | None = None,
                semantic: np.ndarray | None = None, transform: np.ndarray | None = None,
                max_depth: float | None = None, stride: int = 1) -> dict[str, np.ndarray]:
    """Valid pixels of ``depth`` as 3-D points.

    ``depth`` (H, W) metres, 0 = invalid; ``K`` 3x3 of that grid; ``rgb`` (H, W, 3)
    uint8 and ``semantic`` (H, W) class ids of the same grid (optional); ``transform``
    4x4 from camera coordinates to the output frame (None = camera frame). Returns
    ``points`` (M, 3) float64, ``uv`` (M, 2) int pixel columns/rows, plus ``colors``
    (M, 3) float in [0, 1] and ``classes`` (M,) uint8 when given.
    """
    d = np.asarray(depth, np.float64)[::stride, ::stride]
    H, W = d.shape
    vv, uu = np.mgrid[0:H, 0:W]
    uu, vv = uu * stride, vv * stride
    ok = np.isfinite(d) & (d > 0)
    if max_depth is not None:
        ok &= d <= max_depth
    z = d[ok]
    u, v = uu[ok].astype(np.float64), vv[ok].astype(np.float64)
    Kinv = np.linalg.inv(K)
    P = (Kinv @ np.stack([u, v, np.ones_like(u)])).T * z[:, None]
    if transform is not None:
        T = np.asarray(transform, np.float64)
        P = P @ T[:3, :3].T + T[:3, 3]
    out = {"points": P, "uv": np.stack([u, v], 1).astype(np.int64)}
    if rgb is not None:
        out["colors"] = np.asarray(rgb)[v.astype(int), u.astype(int)].astype(np.float64) / 255.0
    if semantic is not None:
        out["classes"] = np.asarray(semantic)[v.astype(int), u.astype(int)].astype(np.uint8)
    return out


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write (M, 3) points and optional (M, 3) colours in [0, 1] as a binary PLY (open3d)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colors, np.float64), 0, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise OSError(f"open3d could not write {path}")
    return path


@dataclass
class OccupancyGrid:
    """Voxel classes ``labels`` (X, Y, Z) uint8 (:data:`EMPTY` = free or unseen) on a body-frame grid.

    Voxel ``(i, j, k)`` spans ``origin + voxel_m * [i, j, k]`` to ``+ voxel_m``; ``counts``
    (X, Y, Z) int32 points per voxel.
    """

    labels: np.ndarray
    counts: np.ndarray
    origin: np.ndarray
    voxel_m: float

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (M, 3) and classes (M,) of the occupied voxels."""
        idx = np.argwhere(self.labels != EMPTY)
        return self.origin + (idx + 0.5) * self.voxel_m, self.labels[tuple(idx.T)]


def semantic_occupancy(points: np.ndarray, classes: np.ndarray, voxel_m: float = 0.25,
                       x_range: tuple[float, float] = (0.0, 40.0), y_range: tuple[float, float] = (-20.0, 20.0),
                       z_range: tuple[float, float] = (-0.5, 4.5), min_points: int = 2,
                       n_classes: int = 10) -> OccupancyGrid:
    """Majority-class voxel grid of body-frame ``points`` (M, 3) with ``classes`` (M,).

    Ranges in metres (x forward, y left, z up); voxels with fewer than ``min_points``
    points stay :data:`EMPTY`. Ties go to the lower class id (deterministic).
    """
    lo = np.array([x_range[0], y_range[0], z_range[0]], np.float64)
    hi = np.array([x_range[1], y_range[1], z_range[1]], np.float64)
    shape = tuple(int(np.ceil((hi[i] - lo[i]) / voxel_m)) for i in range(3))
    P = np.asarray(points, np.float64)
    c = np.asarray(classes, np.int64)
    idx = np.floor((P - lo) / voxel_m).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(shape)), 1) & (c < n_classes)
    flat = np.ravel_multi_index(tuple(idx[ok].T), shape)
    votes = np.zeros((int(np.prod(shape)), n_classes), np.int32)
    np.add.at(votes, (flat, c[ok]), 1)
    counts = votes.sum(1)
    labels = np.where(counts >= min_points, votes.argmax(1), EMPTY).astype(np.uint8)
    return OccupancyGrid(labels.reshape(shape), counts.reshape(shape).astype(np.int32), lo, float(voxel_m))


def class_colours() -> np.ndarray:
    """(n_classes, 3) uint8 RGB of the d3nav classes (the segmentation overlay's palette)."""
    from autolabel.segmentation.overlay import CLASS_COLOURS

    return np.asarray(CLASS_COLOURS, np.uint8)


def occupancy_points(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray]:
    """Occupied voxel centres (M, 3) and their class colours (M, 3) in [0, 1]."""
    pts, cls = grid.centres()
    pal = class_colours()
    col = pal[np.clip(cls, 0, len(pal) - 1)].astype(np.float64) / 255.0
    return pts, col


def occupancy_picture(grid: OccupancyGrid, path: str | Path, title: str = "") -> Path:
    """A 3-D scatter of the occupied voxels coloured by class (matplotlib, PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, col = occupancy_points(grid)
    fig = plt.figure(figsize=(8, 5), dpi=100)
    ax = fig.add_subplot(111, projection="3d")
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=col, s=2, marker="s", depthshade=False)
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.set_zlabel("z up (m)")
    ax.view_init(elev=25, azim=-160)
    ax.set_box_aspect((4, 4, 0.6))
    if title:
        ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def export_frame(depth_dir: str | Path, frames_dir: str | Path, frame_index: int, out_dir: str | Path,
                 segmentation_dir: str | Path | None = None, voxel_m: float = 0.25,
                 max_depth: float = 40.0) -> dict[str, Path]:
    """Write the point cloud (and, with segmentation, the occupancy grid) of one dataset frame.

    Reads ``depth_dir/depth_128x256.npy``, ``frames_dir/frames.npy`` and
    ``camera.json`` (128x256 intrinsics, camera height and pitch), and
    ``segmentation_dir/semantic_128x256.npy`` when given. Points are in the body frame
    when the camera height is known, else in the camera frame. Returns the written paths.
    """
    from autolabel.scale import body_from_camera
    from pipelines.contracts.errors import MissingFileError

    depth_dir, frames_dir, out_dir = Path(depth_dir), Path(frames_dir), Path(out_dir)
    for p in (depth_dir / "depth_128x256.npy", frames_dir / "frames.npy", frames_dir / "camera.json"):
        if not p.is_file():
            raise MissingFileError(p, "needed to export a frame's point cloud")
    depth = np.load(depth_dir / "depth_128x256.npy", mmap_mode="r")
    if not 0 <= frame_index < len(depth):
        from pipelines.contracts.errors import D3navError

        raise D3navError(f"frame {frame_index} out of range: the depth output has {len(depth)} frames "
                         f"(0..{len(depth) - 1})")
    rgb = np.load(frames_dir / "frames.npy", mmap_mode="r")[frame_index]
    cam = json.loads((frames_dir / "camera.json").read_text())
    c = cam["camera_128x256"]
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    height, pitch = cam.get("camera_height_m"), cam.get("camera_pitch_rad") or 0.0
    T = body_from_camera(height, pitch) if height else None
    sem = None
    if segmentation_dir is not None:
        sp = Path(segmentation_dir) / "semantic_128x256.npy"
        if not sp.is_file():
            raise MissingFileError(sp, "segmentation output has no semantic_128x256.npy")
        sem = np.load(sp, mmap_mode="r")[frame_index]
    d = np.asarray(depth[frame_index], np.float32)
    pc = backproject(d, K, np.asarray(rgb), None if sem is None else np.asarray(sem), T, max_depth=max_depth)
    out = {"cloud": write_ply(out_dir / f"{frame_index:06d}_cloud.ply", pc["points"], pc.get("colors"))}
    if sem is not None and T is not None:
        grid = semantic_occupancy(pc["points"], pc["classes"], voxel_m=voxel_m, x_range=(0.0, max_depth))
        pts, col = occupancy_points(grid)
        out["occupancy_ply"] = write_ply(out_dir / f"{frame_index:06d}_occupancy.ply", pts, col)
        np.savez_compressed(out_dir / f"{frame_index:06d}_occupancy.npz", labels=grid.labels,
                            counts=grid.counts, origin=grid.origin, voxel_m=grid.voxel_m)
        out["occupancy_npz"] = out_dir / f"{frame_index:06d}_occupancy.npz"
        out["occupancy_png"] = occupancy_picture(grid, out_dir / f"{frame_index:06d}_occupancy.png",
                                                 f"frame {frame_index}: semantic occupancy ({voxel_m} m voxels)")
    return out
