"""Names inside a dataset folder, written down once (the tree is in the package docstring)."""

from __future__ import annotations

FORMAT_VERSION = "1"
DATASET_FOLDER = "dataset"  # the shards stage's output, and the default build.output's name

CARD_FILE = "README.md"
DATA_FOLDER = "data"  # data/<split>-NNNNN-of-NNNNN.parquet (pipelines.contracts.schema.shard_name)
LABELS_FOLDER = "labels"  # labels/<split>-NNNNN-of-NNNNN.parquet
META_FOLDER = "meta"
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
RECORDINGS_FILE = "meta/recordings.parquet"
TEMPLATES_FILE = "meta/trajectory_templates.parquet"
WINDOWS_FILE = "meta/windows.parquet"
BUILD_FILE = "meta/build.json"  # the build record, written with the card
BUILD_FORMAT = "d3nav-build/1"

WINDOW_COLUMNS = ("split", "recording_id", "start_frame", "n_frames")


def split_glob(folder: str, split: str) -> str:
    """``data/<split>-*``: the shards of one split, as the card's ``data_files`` name them."""
    return f"{folder}/{split}-*"
