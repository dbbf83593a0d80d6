"""The stages of the default build, one module per stage.

``default_pipeline()`` is the DAG ``d3nav build`` runs. Later stages (tracks, vo,
depth, pose_graph, trajectories, segmentation, importance, tokenizer, image_tokens,
trajectory_quantizer, trajectory_tokens, shards) register here as they land.
"""

from __future__ import annotations

from pipelines.engine import Pipeline


def default_stages() -> list:
    from pipelines.stages.dataset import Shards, TrajectoryQuantizerStage, TrajectoryTokens
    from pipelines.stages.depth import Depth
    from pipelines.stages.ingest import Ingest
    from pipelines.stages.pose_graph import PoseGraph, Trajectories
    from pipelines.stages.segmentation import Segmentation
    from pipelines.stages.tokenizer import ImageTokens, ImportanceFromLabels, Tokenizer
    from pipelines.stages.tracks import Tracks
    from pipelines.stages.vo import VisualOdometry

    return [Ingest(), Tracks(), VisualOdometry(), PoseGraph(), Depth(), Segmentation(), Trajectories(),
            TrajectoryQuantizerStage(), TrajectoryTokens(), ImportanceFromLabels(), Tokenizer(), ImageTokens(),
            Shards(labels=("depth", "segmentation", "importance"))]


def default_pipeline() -> Pipeline:
    return Pipeline(default_stages())
