"""Typed errors with messages a user can act on.

Every error raised on bad user input derives from :class:`D3navError`; the CLI turns
them into a one-line message and a non-zero exit code instead of a traceback.
"""

from __future__ import annotations

from pathlib import Path


class D3navError(Exception):
    """Base class of the toolkit's user-facing errors."""


class ConfigError(D3navError):
    """A configuration file or override is invalid (names the dotted key)."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"config key '{key}': {message}")


class PipelineError(D3navError):
    """A pipeline definition is inconsistent (cycle, duplicate output, missing input)."""


class StageFailed(D3navError):
    """A stage failed for one recording (or for the global scope)."""

    def __init__(self, stage: str, recording: str | None, cause: BaseException | str):
        self.stage = stage
        self.recording = recording
        self.cause = cause
        where = f"recording '{recording}'" if recording else "global scope"
        super().__init__(f"stage '{stage}' failed for {where}: {cause}")


class SourceError(D3navError):
    """A recording cannot be read. Always names the file and what was expected."""

    def __init__(self, path: str | Path | None, message: str):
        self.path = None if path is None else Path(path)
        prefix = f"{path}: " if path is not None else ""
        super().__init__(prefix + message)


class MissingFileError(SourceError):
    """A file or folder the source needs does not exist (or a folder is empty)."""


class CalibrationError(SourceError):
    """Calibration is missing a key or has an invalid value."""


class CorruptFileError(SourceError):
    """A file exists but cannot be decoded (truncated video, broken PNG, bad CSV)."""


class TimestampError(SourceError):
    """Timestamps are non-monotonic, duplicated beyond recovery, or mismatched."""


class FrameSizeError(SourceError):
    """Frames of one recording do not all have the same size."""


class SpecError(D3navError):
    """A recording spec string (``kind:path?key=value``) is malformed or escapes its folder."""


class PoseError(D3navError):
    """Poses that cannot be evaluated (too few finite frames, mismatched lengths)."""


class DatasetError(D3navError):
    """A built dataset (shards, meta) is inconsistent or corrupt."""
