"""Splits for a build without a config file (``d3nav build SPEC [SPEC ...]``).

Whole recordings go to the splits while there are enough of them: with three or more,
the last is the test split, the one before it validation, the rest train. With fewer,
the missing splits are made from time blocks of the recordings (``clip=START-END`` in
their specs; :mod:`pipelines.sources.spec`):

- one recording: train, validation and test blocks of 70 / 15 / 15 % of its length;
- two: the first is train, the second is cut into a validation and a test block.

Blocks are contiguous, do not overlap and are separated by at least the trajectory
horizon, so no path or window crosses from one split into another (each block is also
its own recording through odometry, so nothing is estimated across a split).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from pipelines.contracts.errors import ConfigError
from pipelines.contracts.schema import TRAJ_HORIZON_S

# The shares of one recording's length (after the gaps) for train, validation and test.
BLOCK_SHARES = (0.70, 0.15, 0.15)
# The shortest block worth cutting, seconds.
MIN_BLOCK_S = 2.0
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm", ".mts", ".ts")


@dataclass(frozen=True)
class PlannedRecording:
    spec: str  # with id= (and clip= for a time block)
    id: str
    split: str


def spec_of(text: str) -> str:
    """A recording spec from what the user typed: a spec as it is, a plain video file as
    ``video:PATH``; anything else is a :class:`ConfigError` naming the accepted forms."""
    if ":" in text.split("/", 1)[0] and not Path(text).exists():
        return text
    p = Path(text)
    if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES:
        return f"video:{text}"
    if p.exists():
        raise ConfigError("recordings", f"{text!r} is not a video file ({', '.join(VIDEO_SUFFIXES)}): give it as a "
                                        "recording spec, e.g. kitti:DIR, bdd:DIR or video:FILE?calib=... "
                                        "(d3nav sources lists them)")
    raise ConfigError("recordings", f"{text!r}: no such file, and not a recording spec (kind:PATH?key=value)")


def plan_splits(recordings: list[tuple[str, str, float]], horizon_s: float = TRAJ_HORIZON_S,
                ) -> tuple[list[PlannedRecording], str]:
    """``recordings``: ``(spec, id, duration_s)`` each; the planned recordings and a sentence
    for the card saying how the splits were made. A recording too short for its blocks is a
    recording too short to cut goes to train whole (the sentence says which splits are missing
    and the length cutting would need)."""
    from pipelines.sources.spec import parse_spec

    if not recordings:
        raise ConfigError("recordings", "no recordings given")
    n = len(recordings)
    if n >= 3:
        out = [PlannedRecording(_with(s, rid), rid, "train") for s, rid, _ in recordings[:-2]]
        out.append(PlannedRecording(_with(recordings[-2][0], recordings[-2][1]), recordings[-2][1], "validation"))
        out.append(PlannedRecording(_with(recordings[-1][0], recordings[-1][1]), recordings[-1][1], "test"))
        return out, (f"whole recordings: {n - 2} train, the last but one validation, the last test")
    gap = float(horizon_s)

    def blocks(spec: str, rid: str, dur: float, splits: tuple[str, ...], shares: tuple[float, ...]):
        free = dur - gap * (len(splits) - 1)
        t, res = 0.0, []
        for i, (split, share) in enumerate(zip(splits, shares, strict=True)):
            end = dur if i == len(splits) - 1 else t + free * share / sum(shares)
            sid = f"{rid}-{split}"
            res.append(PlannedRecording(_with(spec, sid, (round(t, 3), round(end, 3))), sid, split))
            t = end + gap
        return res

    parse_spec(recordings[0][0])  # a bad spec fails here, before any planning
    last = recordings[-1]
    cut = ("train", "validation", "test") if n == 1 else ("validation", "test")
    need = gap * (len(cut) - 1) + MIN_BLOCK_S * len(cut)
    if last[2] < need:
        # too short to cut: no dead end, the whole recordings train and the card says what is missing
        out = [PlannedRecording(_with(s, rid), rid, "train") for s, rid, _ in recordings]
        return out, (f"'{last[1]}' lasts {last[2]:.1f} s, too short to cut into {' and '.join(cut)} blocks "
                     f"{gap:g} s apart (needs at least {need:.0f} s), so every recording is train and the dataset "
                     f"has no {' or '.join(s for s in ('validation', 'test'))} split: give more or longer recordings "
                     f"for held-out splits")
    if n == 1:
        s, rid, dur = recordings[0]
        out = blocks(s, rid, dur, ("train", "validation", "test"), BLOCK_SHARES)
        how = (f"time blocks of one recording: train, validation and test are {BLOCK_SHARES[0]:.0%} / "
               f"{BLOCK_SHARES[1]:.0%} / {BLOCK_SHARES[2]:.0%} of its length, {gap:g} s apart")
    else:
        (s1, r1, _), (s2, r2, d2) = recordings
        out = [PlannedRecording(_with(s1, r1), r1, "train"),
               *blocks(s2, r2, d2, ("validation", "test"), (0.5, 0.5))]
        how = f"the first recording is train; validation and test are the two halves of the second, {gap:g} s apart"
    return out, how + " (clip=START-END in the specs; no window or path crosses a split)"


def _with(spec: str, rid: str, clip: tuple[float, float] | None = None) -> str:
    from pipelines.sources.spec import parse_spec

    s = parse_spec(spec)
    return dataclasses.replace(s, id=rid, clip=clip if clip is not None else s.clip).to_text()
