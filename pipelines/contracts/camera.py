"""The camera model: pinhole intrinsics in pixels plus OpenCV distortion ``(k1, k2, p1, p2, k3)``.

Camera coordinates follow OpenCV (x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics in pixels plus OpenCV distortion, for frames of ``width x height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    # Stereo baseline times fx (ORB-SLAM's ``Camera.bf``), pixels * metres; None if unknown.
    bf: float | None = None

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.dist)

    def scaled(self, sx: float, sy: float, width: int, height: int) -> CameraModel:
        """Intrinsics after resizing the image by ``(sx, sy)`` to ``width x height``.

        Pixel centres convention: u' = (u + 0.5) * sx - 0.5.
        """
        return CameraModel(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
            dist=self.dist,
            bf=None if self.bf is None else self.bf * sx,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> CameraModel:
        """Intrinsics after cropping a ``width x height`` window whose top-left is ``(x0, y0)``."""
        return CameraModel(
            fx=self.fx,
            fy=self.fy,
            cx=self.cx - x0,
            cy=self.cy - y0,
            width=width,
            height=height,
            dist=self.dist,
            bf=self.bf,
        )

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "dist": list(self.dist),
            "bf": self.bf,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        return cls(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
            dist=tuple(float(x) for x in d.get("dist", (0, 0, 0, 0, 0))),
            bf=None if d.get("bf") is None else float(d["bf"]),
        )
