"""Recording sources: one reader per layout, all implementing :class:`Recording`.

``open_recording("kitti:sequences/06")`` parses a spec and opens the reader it names;
readers (and OpenCV) are imported only when a recording of their kind is opened.
"""

from pipelines.contracts.camera import CameraModel
from pipelines.sources.base import Recording
from pipelines.sources.spec import SOURCES, RecordingSpec, open_recording, parse_spec

__all__ = ["SOURCES", "CameraModel", "Recording", "RecordingSpec", "open_recording", "parse_spec"]
