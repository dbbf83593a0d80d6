"""The stages of the default build, one module per stage.

``default_pipeline()`` is the DAG ``d3nav build`` runs. Each stage's module names the
files it writes (constants) and holds the reader of its main output.
"""

from __future__ import annotations

from pipelines.engine import Pipeline


def default_stages() -> list:
    from pipelines.stages.depth import Depth
    from pipelines.stages.image_tokens import ImageTokens
    from pipelines.stages.importance import ImportanceFromLabels
    from pipelines.stages.ingest import Ingest
    from pipelines.stages.pose_graph import PoseGraph
    from pipelines.stages.segmentation import Segmentation
    from pipelines.stages.shards import Shards
    from pipelines.stages.tokenizer import Tokenizer
    from pipelines.stages.tracks import Tracks
    from pipelines.stages.trajectories import Trajectories
    from pipelines.stages.trajectory_quantizer import TrajectoryQuantizerStage
    from pipelines.stages.trajectory_tokens import TrajectoryTokens
    from pipelines.stages.vo import VisualOdometry

    return [Ingest(), Tracks(), VisualOdometry(), PoseGraph(), Depth(), Segmentation(), Trajectories(),
            TrajectoryQuantizerStage(), TrajectoryTokens(), ImportanceFromLabels(), Tokenizer(), ImageTokens(),
            Shards(labels=("depth", "segmentation", "importance"))]


def default_pipeline() -> Pipeline:
    return Pipeline(default_stages())
