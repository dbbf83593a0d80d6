"""The synthetic world: a seeded, procedural 3-D world of unstructured traffic.

Rendered on the CPU by ray casting (open3d ``RaycastingScene``) and written as a
``bdd``-layout folder plus ``gt/`` ground truth (layout: :mod:`.writer`).

Modules, in the order a world is made:

- :mod:`.config`: :class:`WorldConfig` (every parameter), :func:`spec_identity`;
- :mod:`.road`: the centreline (straights, curves, sharp turns) and its layout;
- :mod:`.ego`: kinematic bicycle driven along the road at the IMU rate;
- :mod:`.scene`, :mod:`.meshes`: static geometry (road, kerbs, buildings, trees, poles);
- :mod:`.agents`: composite agent meshes and their motion (weaving, cut-ins, crossings);
- :mod:`.textures`, :mod:`.render`: procedural textures, shading, ray casting;
- :mod:`.sensors`: GPS / IMU / wheel-speed streams;
- :mod:`.writer`: :func:`generate`; :mod:`.recording`: :class:`SyntheticRecording`,
  :func:`open_synthetic` and the ``synthetic`` kind's declaration (``KIND``);
  :mod:`.preview`: :func:`preview.contact_sheet`.

Example::

    from pipelines.sources.synthetic import WorldConfig, generate, SyntheticRecording
    path = generate(WorldConfig.from_params({"seed": 3, "frames": 100}), Path("/tmp/w"))
    rec = SyntheticRecording(path)
    rec.frame(0), rec.ground_truth.depth(0), rec.imu()
"""

from pipelines.sources.synthetic.config import (
    GENERATOR_VERSION,
    WorldConfig,
    default_id,
    spec_identity,
)
from pipelines.sources.synthetic.recording import GroundTruth, SyntheticRecording, open_synthetic
from pipelines.sources.synthetic.writer import generate

__all__ = [
    "GENERATOR_VERSION",
    "GroundTruth",
    "SyntheticRecording",
    "WorldConfig",
    "default_id",
    "generate",
    "open_synthetic",
    "spec_identity",
]
