"""Depth labels: base estimators, depth boosting, metric scale, metrics, point clouds.

Modules:

- :mod:`.base`: the :class:`DepthEstimator` interface, :class:`View`, :class:`Prediction`;
- backends — :mod:`.multiview` (weights-free plane sweep over neighbouring frames with
  metric poses; the default for monocular video), :mod:`.sgbm` (rectified stereo),
  :mod:`.source` (depth the recording provides), :mod:`.transformers_backend`
  (DPT / Depth-Anything from a local, sha256-pinned folder);
- :mod:`.boosting`: multi-resolution merge and patch refinement for any backend;
- :mod:`.metric`: relative → metric depth from VO landmarks, the road plane or reference depth;
- :mod:`.metrics`: AbsRel, SqRel, RMSE, RMSE-log, δ thresholds, depth-edge F-score;
- :mod:`.pointcloud`: coloured point clouds and semantic occupancy grids (PLY via open3d).

Example::

    from autolabel.depth import make_estimator
    from autolabel.depth.boosting import boost
    est = make_estimator("multiview")
    pred = est.estimate(view, (128, 256))      # or boost(est, view).merged
"""

from __future__ import annotations

from autolabel.depth.base import (
    FLAG_NAMES,
    KINDS,
    METRIC,
    RELATIVE_DEPTH,
    RELATIVE_INVERSE,
    DepthEstimator,
    Neighbour,
    Prediction,
    View,
)

BACKENDS = ("multiview", "sgbm", "source", "transformers")


def make_estimator(name: str, **options) -> DepthEstimator:
    """Construct a backend by name; ``options`` go to its constructor.

    ``multiview``: ``config`` (:class:`~autolabel.depth.multiview.PlaneSweepConfig`);
    ``sgbm``: ``config`` (:class:`~autolabel.depth.sgbm.SGBMConfig`); ``source``:
    ``max_depth_m``; ``transformers``: ``path``, ``sha256``, ``device``.
    """
    if name == "multiview":
        from autolabel.depth.multiview import PlaneSweep

        return PlaneSweep(**options)
    if name == "sgbm":
        from autolabel.depth.sgbm import SGBMStereo

        return SGBMStereo(**options)
    if name == "source":
        from autolabel.depth.source import SourceDepth

        return SourceDepth(**options)
    if name == "transformers":
        from autolabel.depth.transformers_backend import TransformersDepth

        return TransformersDepth(**options)
    raise ValueError(f"unknown depth backend {name!r}; expected one of {', '.join(BACKENDS)}")


__all__ = ["BACKENDS", "FLAG_NAMES", "KINDS", "METRIC", "RELATIVE_DEPTH", "RELATIVE_INVERSE", "DepthEstimator",
           "Neighbour", "Prediction", "View", "make_estimator"]
