"""Where d3nav's own segmenter checkpoints live, and which one is used when none is named.

Two models, both ``d3nav train-segmenter``: :data:`REAL_CHECKPOINT` (``make segmenter``:
CamVid's real train frames with the synthetic world) and :data:`SYNTHETIC_CHECKPOINT`
(``make segmenter-synthetic``: the same recipe without CamVid, for users without it). The
build's auto mode and ``d3nav eval-segmentation`` both take the real-frame model when it is
there and the synthetic-only one otherwise, through :func:`preferred_checkpoint` (the build
from its base folder, ``eval-segmentation`` from the working directory: the same files when
run from the repository). No torch here: the stage imports it at plan time.
"""

from __future__ import annotations

from pathlib import Path

REAL_CHECKPOINT = "work/models/segmenter.pt"
SYNTHETIC_CHECKPOINT = "work/models/segmenter-synthetic.pt"


def resolve(path: str, base: Path) -> Path:
    """``path`` with ``~`` expanded; relative paths are taken from ``base``."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(base) / p


def preferred_checkpoint(base: Path, default: str = REAL_CHECKPOINT) -> Path:
    """The checkpoint to use when none is named: ``default`` (relative to ``base``), or the
    synthetic-only model when ``default`` is :data:`REAL_CHECKPOINT`, absent, and the
    synthetic-only one exists. A ``default`` the user chose has no fall-back. The path
    returned may not exist (then it is the one to train)."""
    path = resolve(default, base)
    if not path.is_file() and default == REAL_CHECKPOINT:
        fallback = resolve(SYNTHETIC_CHECKPOINT, base)
        if fallback.is_file():
            return fallback
    return path
