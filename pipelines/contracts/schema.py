"""The shared contracts of DESIGN.md, defined once: frame format, token vocabulary,
world-model sequence layout and the Parquet schema of the dataset's frame rows.

Every writer and reader imports these; no other module hard-codes a token id, a
column name or a shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ---------------------------------------------------------------- frames fed to the tokenizer
FRAME_HEIGHT = 128
FRAME_WIDTH = 256
FRAME_CHANNELS = 3


def frame_to_model(frame_u8: np.ndarray) -> np.ndarray:
    """(H, W, 3) or (B, H, W, 3) uint8 RGB → float32 channels-first in [-1, 1]."""
    x = np.asarray(frame_u8, dtype=np.float32) / 127.5 - 1.0
    return np.moveaxis(x, -1, -3)


def model_to_frame(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`frame_to_model` (values clipped to [-1, 1], rounded)."""
    x = np.clip(np.moveaxis(np.asarray(x, dtype=np.float32), -3, -1), -1.0, 1.0)
    return np.round((x + 1.0) * 127.5).astype(np.uint8)


# ---------------------------------------------------------------- trajectories
TRAJ_WAYPOINTS = 8  # N
TRAJ_HORIZON_S = 4.0  # H
DEFAULT_FPS = 10.0
DEFAULT_IMAGE_TOKENS = 128  # T: 8 x 16 grid
DEFAULT_IMAGE_VOCAB = 1024  # V_img
DEFAULT_TRAJ_VOCAB = 256  # K (the most the build chooses from the train paths)
# The world model's default window (models.gpt_train.GPTTrainConfig): input frames, output
# frames, seconds between frames; the build reports splits too short for it.
GPT_WINDOW = (3, 3, 0.5)


# ---------------------------------------------------------------- token vocabulary
@dataclass(frozen=True)
class Vocab:
    """Token ids of the world model, derived from the sizes in ``meta/info.json``.

    ``[0, V_img)`` image codes; ``[V_img, V_img + K)`` trajectory templates; then
    ``BOS_FRAME``, ``BOS_TRAJ``, ``EOS``, ``PAD``.
    """

    image_vocab: int = DEFAULT_IMAGE_VOCAB
    traj_vocab: int = DEFAULT_TRAJ_VOCAB

    @property
    def traj_offset(self) -> int:
        return self.image_vocab

    @property
    def bos_frame(self) -> int:
        return self.image_vocab + self.traj_vocab

    @property
    def bos_traj(self) -> int:
        return self.bos_frame + 1

    @property
    def eos(self) -> int:
        return self.bos_frame + 2

    @property
    def pad(self) -> int:
        return self.bos_frame + 3

    @property
    def size(self) -> int:
        return self.bos_frame + 4

    def traj_token(self, template: int) -> int:
        if not 0 <= template < self.traj_vocab:
            raise ValueError(f"template index {template} outside [0, {self.traj_vocab})")
        return self.traj_offset + int(template)

    def template_of(self, token: int) -> int:
        t = int(token) - self.traj_offset
        if not 0 <= t < self.traj_vocab:
            raise ValueError(f"token {token} is not a trajectory token")
        return t

    def to_dict(self) -> dict:
        return {
            "image_vocab": self.image_vocab,
            "traj_vocab": self.traj_vocab,
            "traj_offset": self.traj_offset,
            "BOS_FRAME": self.bos_frame,
            "BOS_TRAJ": self.bos_traj,
            "EOS": self.eos,
            "PAD": self.pad,
            "vocab_size": self.size,
        }

    @classmethod
    def from_info(cls, info: dict) -> Vocab:
        """From a dataset's ``meta/info.json`` dict."""
        v = cls(image_vocab=int(info["V_img"]), traj_vocab=int(info["K"]))
        ids = info.get("token_ids")
        if ids and (ids.get("BOS_FRAME") != v.bos_frame or ids.get("PAD") != v.pad):
            raise ValueError(f"meta/info.json token_ids {ids} disagree with sizes V_img={v.image_vocab}, K={v.traj_vocab}")
        return v


# ---------------------------------------------------------------- sequence layout
def frame_block_len(tokens_per_frame: int) -> int:
    """BOS_FRAME + past trajectory token + T image tokens."""
    return 2 + tokens_per_frame


def sequence_len(n_in: int, n_out: int, tokens_per_frame: int) -> int:
    """Length of one training window before padding (DESIGN.md layout)."""
    return (n_in + n_out) * frame_block_len(tokens_per_frame) + 2 + 1


def build_context(vocab: Vocab, image_tokens: np.ndarray, past_templates: np.ndarray) -> np.ndarray:
    """The input part of a window: ``BOS_FRAME past_traj_token(i) image_tokens(i)`` per frame.

    ``image_tokens``: (F, T) ints in [0, V_img); ``past_templates``: (F,) template indices
    in [0, K). Returns int64 (F * (T + 2),): what the world model sees before
    ``BOS_TRAJ`` (the driving agent's prompt; the start of :func:`build_sequence`).
    """
    image_tokens = np.asarray(image_tokens)
    if image_tokens.ndim != 2 or len(past_templates) != len(image_tokens):
        raise ValueError(f"image tokens {image_tokens.shape} and {len(past_templates)} past templates do not pair up")
    blocks = [np.concatenate([[vocab.bos_frame, vocab.traj_token(int(past_templates[j]))],
                              image_tokens[j].astype(np.int64)]) for j in range(len(image_tokens))]
    return np.concatenate(blocks).astype(np.int64) if blocks else np.zeros(0, np.int64)


def build_sequence(vocab: Vocab, image_tokens: np.ndarray, past_templates: np.ndarray,
                   future_template: int, n_in: int, block_size: int | None = None) -> np.ndarray:
    """Lay out one window as DESIGN.md fixes it.

    ``image_tokens``: (F_in + F_out, T) ints in [0, V_img); ``past_templates``:
    (F_in + F_out,) template indices in [0, K); ``future_template``: the future
    template of the last input frame. Returns int64 (L,), padded with PAD to
    ``block_size`` when given.
    """
    image_tokens = np.asarray(image_tokens)
    past_templates = np.asarray(past_templates)
    seq = np.concatenate([build_context(vocab, image_tokens[:n_in], past_templates[:n_in]),
                          [vocab.bos_traj, vocab.traj_token(int(future_template))],
                          build_context(vocab, image_tokens[n_in:], past_templates[n_in:]),
                          [vocab.eos]]).astype(np.int64)
    if block_size is not None:
        if seq.size > block_size:
            raise ValueError(f"window of {seq.size} tokens exceeds the block size {block_size}")
        seq = np.concatenate([seq, np.full(block_size - seq.size, vocab.pad, dtype=np.int64)])
    return seq


def parse_sequence(vocab: Vocab, seq: np.ndarray, n_in: int, n_out: int, tokens_per_frame: int):
    """Inverse of :func:`build_sequence`: (image_tokens, past_templates, future_template)."""
    seq = np.asarray(seq)
    b = frame_block_len(tokens_per_frame)
    blocks, past = [], []
    pos = 0

    def take_frame(pos: int) -> int:
        if seq[pos] != vocab.bos_frame:
            raise ValueError(f"expected BOS_FRAME at {pos}, got {seq[pos]}")
        past.append(vocab.template_of(seq[pos + 1]))
        blocks.append(seq[pos + 2: pos + b])
        return pos + b

    for _ in range(n_in):
        pos = take_frame(pos)
    if seq[pos] != vocab.bos_traj:
        raise ValueError(f"expected BOS_TRAJ at {pos}, got {seq[pos]}")
    future = vocab.template_of(seq[pos + 1])
    pos += 2
    for _ in range(n_out):
        pos = take_frame(pos)
    if seq[pos] != vocab.eos:
        raise ValueError(f"expected EOS at {pos}, got {seq[pos]}")
    if np.any(seq[pos + 1:] != vocab.pad):
        raise ValueError("non-PAD tokens after EOS")
    return np.stack(blocks), np.asarray(past), future


# ---------------------------------------------------------------- Parquet schema
def frame_schema(tokens_per_frame: int = DEFAULT_IMAGE_TOKENS, waypoints: int = TRAJ_WAYPOINTS):
    """The ``default`` config's frame-row schema (pyarrow), DESIGN.md table."""
    import pyarrow as pa

    traj = pa.list_(pa.float32(), 2 * waypoints)
    return pa.schema([
        pa.field("recording_id", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("image_tokens", pa.list_(pa.uint16(), tokens_per_frame), nullable=False),
        pa.field("traj_future", traj, nullable=False),
        pa.field("traj_past", traj, nullable=False),
        pa.field("traj_future_valid", pa.bool_(), nullable=False),
        pa.field("traj_past_valid", pa.bool_(), nullable=False),
        pa.field("traj_future_token", pa.int16(), nullable=False),
        pa.field("traj_past_token", pa.int16(), nullable=False),
        pa.field("pose", pa.list_(pa.float32(), 12), nullable=False),
        pa.field("speed_mps", pa.float32(), nullable=False),
        pa.field("yaw_rate", pa.float32(), nullable=False),
        pa.field("gps_lat", pa.float64(), nullable=True),
        pa.field("gps_lon", pa.float64(), nullable=True),
        # why the ego drives as it does (source ground truth, e.g. the synthetic world's
        # causes); null where the source does not say
        pa.field("cause", pa.string(), nullable=True),
    ])


def labels_schema():
    """The optional ``labels`` config: per-frame 128x256 PNG bytes."""
    import pyarrow as pa

    return pa.schema([
        pa.field("recording_id", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("depth_png", pa.binary(), nullable=True),  # uint16 millimetres
        pa.field("semantic_png", pa.binary(), nullable=True),  # uint8 d3nav class ids
        pa.field("importance_png", pa.binary(), nullable=True),  # uint8, map * 255
    ])


SPLITS = ("train", "validation", "test")


def shard_name(split: str, index: int, count: int) -> str:
    """``data/<split>-00000-of-00004.parquet`` (Hugging Face naming)."""
    return f"{split}-{index:05d}-of-{count:05d}.parquet"


def require_readable_parquet(paths, error: type[Exception] | None = None) -> None:
    """Raise ``error`` (default :class:`~pipelines.contracts.errors.DatasetError`) naming the first of
    ``paths`` whose Parquet footer cannot be read (a truncated or overwritten shard), before
    any reader trips on it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipelines.contracts.errors import DatasetError

    for p in paths:
        try:
            pq.read_metadata(p)
        except (pa.ArrowInvalid, OSError) as e:
            raise (error or DatasetError)(f"{p}: not a readable Parquet file ({e}); the dataset is damaged: "
                               f"`d3nav validate` lists every problem, a rebuild replaces it") from None
