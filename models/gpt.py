"""The GPT world model: a decoder-only transformer over DESIGN.md's token sequences.

One file, read top to bottom: config and named sizes, the layout-derived positions,
attention with a KV cache, the block, the model, the weighted loss. Decoding (the
trajectory template, future frames) is :mod:`models.gpt_sample`.

Sequence (DESIGN.md, built by :func:`pipelines.contracts.schema.build_sequence`)::

    for each input frame:  BOS_FRAME  past_traj  img[0..T)
    then:                  BOS_TRAJ   future_traj
    for each output frame: BOS_FRAME  past_traj  img[0..T)
    EOS, PAD ...

or, for token streams without trajectories (commaVQ, the pre-training phase), the
*frames-only* layout ``for each frame: BOS_FRAME img[0..T)`` (``traj_slots=False``).

Positions (our choice, documented): every token gets

- a **frame-index** embedding (which frame block of the window it lies in),
- a **slot** embedding: its role (BOS_FRAME, past trajectory, image, BOS_TRAJ, future
  trajectory, EOS, PAD) plus, for image tokens, a **row** and a **column** embedding of
  its cell in the ``grid_h x grid_w`` token grid (factorised so that the 128 cells share
  8 + 16 vectors; attention can match "same cell, previous frame" with a sum of a row
  match and a column match),
- the **history of the slot being predicted**: the tokens of the same slot in the
  previous ``history_frames`` frame blocks (lag 1, 2, ...), as token embeddings (lag 1
  added as is, all lags also through one learned projection of their concatenation).
  Frame-to-frame persistence is the strongest regularity of driving video (35 % of
  commaVQ tokens equal the token one frame earlier in the same cell; a count table on
  that one token gives 3.75 nats where a per-position unigram gives 6.6). Handing the
  cell's recent tokens to the position that predicts the cell lets the tied output
  head score "keep it or move to a similar code" from the first layer, where a model
  trained on a thousand frames would otherwise have to discover the lookup through
  attention first (measured on commaVQ: see ``models/commavq.py``). It is causal:
  every looked-up token lies in an earlier frame block.
  The future-trajectory slot (predicted at BOS_TRAJ, after the input frames) gets, with
  ``traj_history``, the past-trajectory tokens of the last input frames (lag 1 = the
  last input frame's) in the same way. Past and future templates share their ids (the
  past mirrored), so "the same id" is the constant-velocity answer, scored from the
  first layer; the deviations (a decelerating past that ends in a stop) are learnt from
  there, instead of the last frame's past token having to be found 129 positions back
  through attention. Measured alone on the world-model build it changed little: the
  model's failure on stops was memorising the training drives' image tokens, which the
  fine-tuning's image noise addresses (``models.gpt_train.cpu_recipe``).

All of these are computed from the token ids themselves (:func:`layout_positions`),
so a prefix being generated gets the same positions as a training window.

The trajectory prior (``traj_prior``): the logits of the future-trajectory token get a
fixed (K, K) table added, row = the last input frame's past template, holding the
training windows' log p(future | past) with unigram back-off (a count table; the
fine-tuning fits it and chooses its back-off on the validation windows before the first
step). The network then learns the correction to the table that the frames justify (a
pedestrian ahead, a bend) instead of the table itself: with ~15 training windows per
template the count table is hard to beat from scratch (on the world-model build it read
top-1 0.145 on the test drives where the model trained without it read 0.131), and an
untrained correction starts the fine-tuning at the table's answer. It is the trained
output bias of a classifier initialised to the log class frequencies, conditioned on
one token; the layout and the losses are unchanged. In training the table can be
cross-fitted (``forward``'s ``prior_fold``, :meth:`GPT.set_traj_prior_folds`): each
training window gets the row of a table fitted without its own drive, because the full
table has counted the window itself and its near-copies from the same drive, so on the
training windows it is right far more often than on a new drive, and a correction learnt
on top of it learns to trust it that much. Evaluation and inference use the full table.

Named sizes follow the layer counts of the D³Nav paper's Table 1 (XS, S, M, L, XL =
6, 12, 24, 36, 48 layers); widths and heads are ours, the GPT-2 family's for the
shared depths (S = GPT-2 small, M = medium, L = large, XL = XL) and 384 x 6 heads for
XS. ``tiny`` is for tests, ``cpu`` for the commaVQ run on two CPU cores.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from pipelines.contracts.errors import D3navError
from pipelines.contracts.schema import Vocab

# ---------------------------------------------------------------- errors


class WorldModelError(D3navError, ValueError):
    """Bad input to the world model, its data or its checkpoints (a ValueError)."""


class ContextTooLongError(WorldModelError):
    """A sequence is longer than the model's block size (or has too many frames)."""


class ConfigMismatchError(WorldModelError):
    """A checkpoint's model config differs from the one asked for."""


# ---------------------------------------------------------------- config

# Slot roles (embedding rows of ``GPT.wke``); image cells add a row and a column vector.
KIND_IMAGE, KIND_BOS_FRAME, KIND_PAST_TRAJ, KIND_BOS_TRAJ, KIND_FUTURE_TRAJ, KIND_EOS, KIND_PAD, KIND_OTHER = range(8)
N_KINDS = 8

SIZES: dict[str, dict[str, int]] = {
    "tiny": dict(n_layer=2, n_head=2, n_embd=32),
    "cpu": dict(n_layer=4, n_head=4, n_embd=128),
    "XS": dict(n_layer=6, n_head=6, n_embd=384),
    "S": dict(n_layer=12, n_head=12, n_embd=768),
    "M": dict(n_layer=24, n_head=16, n_embd=1024),
    "L": dict(n_layer=36, n_head=20, n_embd=1280),
    "XL": dict(n_layer=48, n_head=25, n_embd=1600),
}

# Fields that change the shapes of the weights: a checkpoint must match them to resume.
ARCH_FIELDS = ("image_vocab", "traj_vocab", "tokens_per_frame", "grid_h", "grid_w", "block_size",
               "max_frames", "n_layer", "n_head", "n_embd", "bias", "history_frames", "traj_history", "traj_prior")


@dataclass
class GPTConfig:
    image_vocab: int = 1024  # V_img of meta/info.json (the tokenizer's codebook)
    traj_vocab: int = 256  # K of meta/info.json (the trajectory templates); 0 for token streams without trajectories
    tokens_per_frame: int = 128  # T: the 8 x 16 grid of the default tokenizer
    grid_h: int = 8  # rows of the token grid (T = grid_h * grid_w), row-major flattening
    grid_w: int = 16  # columns of the token grid
    traj_slots: bool = True  # DESIGN.md layout (past-trajectory slot per frame); False = frames-only layout
    block_size: int = 4096  # the context limit: 6 + 6 frames of T = 128 need 1563
    max_frames: int = 16  # frame-index embeddings: 6 input + 6 output frames with room to spare
    n_layer: int = 6  # XS of the paper's Table 1
    n_head: int = 6  # 64-dim heads, as in GPT-2
    n_embd: int = 384  # XS width
    dropout_emb: float = 0.0  # on the summed input embeddings; raise for small data sets
    dropout_resid: float = 0.0  # on each residual branch (attention output and MLP output)
    dropout_attn: float = 0.0  # on the attention weights inside scaled_dot_product_attention
    bias: bool = False  # no biases in Linear / LayerNorm: a little faster, as good (nanoGPT)
    history_frames: int = 3  # same-slot tokens of this many earlier frames as inputs (module doc); 0 = plain GPT
    # the future-trajectory slot's history: the past-trajectory tokens of the last history_frames
    # input frames handed to the position that predicts it (module doc); False = none (checkpoints before 2026-12-24)
    traj_history: bool = False
    # a fixed (K, K) table of log p(future template | the last input frame's past template) added to
    # the future-trajectory logits (module doc, "The trajectory prior"); set by the fine-tuning from
    # the training windows. False = none (checkpoints before 2026-12-25)
    traj_prior: bool = False

    def __post_init__(self):
        if self.grid_h * self.grid_w != self.tokens_per_frame:
            raise WorldModelError(f"grid {self.grid_h}x{self.grid_w} does not hold T={self.tokens_per_frame} tokens")
        if self.n_embd % self.n_head:
            raise WorldModelError(f"n_embd={self.n_embd} is not a multiple of n_head={self.n_head}")

    @property
    def vocab(self) -> Vocab:
        return Vocab(image_vocab=self.image_vocab, traj_vocab=self.traj_vocab)

    @property
    def vocab_size(self) -> int:
        return self.vocab.size

    @property
    def frame_block(self) -> int:
        """Tokens per frame block: BOS_FRAME [+ past trajectory] + T image tokens."""
        return 1 + int(self.traj_slots) + self.tokens_per_frame

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GPTConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigMismatchError(f"unknown model config keys {unknown}; known: {sorted(names)}")
        return cls(**d)

    @classmethod
    def from_size(cls, size: str, **overrides) -> GPTConfig:
        if size not in SIZES:
            raise WorldModelError(f"unknown model size {size!r}; known: {list(SIZES)}")
        return cls(**{**SIZES[size], **overrides})

    def arch_diff(self, other: GPTConfig) -> dict[str, tuple]:
        """Architecture fields that differ: ``{name: (self's, other's)}``."""
        return {k: (getattr(self, k), getattr(other, k)) for k in ARCH_FIELDS if getattr(self, k) != getattr(other, k)}


def grid_of(info: dict, tokens_per_frame: int) -> tuple[int, int]:
    """Token grid: ``info["grid"]`` when the dataset states it, else the 1:2 aspect of the
    128x256 frames (T = 128 → 8 x 16, T = 512 → 16 x 32)."""
    if "grid" in info:
        h, w = (int(x) for x in info["grid"])
    else:
        h = int(round(math.sqrt(tokens_per_frame / 2)))
        w = tokens_per_frame // max(h, 1)
    if h * w != tokens_per_frame:
        raise WorldModelError(f"meta/info.json: T={tokens_per_frame} is not a {h}x{w} grid; state 'grid': [h, w]")
    return h, w


# ---------------------------------------------------------------- positions from the layout


def layout_positions(idx: torch.Tensor, cfg: GPTConfig) -> dict[str, torch.Tensor]:
    """Frame index, slot role, grid cell and previous-frame token of every position.

    ``idx``: (B, L) token ids of windows that start at a frame block (or with stray
    tokens before the first BOS_FRAME, which get role OTHER). Returns (B, L) tensors:
    ``frame`` (block index, 0 before the first block), ``kind`` (KIND_*), ``row``,
    ``col`` (0 outside image slots), ``block_start`` (position of the latest BOS_FRAME at or
    before each position, -1 before the first); ``prev`` (B, L, history_frames): the tokens of the
    slot that position i predicts (the slot of i + 1) in the 1st, 2nd, ... earlier frame
    block (with ``cfg.traj_history``, at BOS_TRAJ: the past-trajectory tokens of the last,
    second-last, ... frame block), with ``prev_ok`` (bool, same shape) false where there is none.
    """
    v = cfg.vocab
    b, n = idx.shape
    ar = torch.arange(n, device=idx.device).expand(b, n)
    neg = torch.full_like(ar, -1)
    is_bf = idx == v.bos_frame
    last_bf = torch.where(is_bf, ar, neg).cummax(1).values  # position of the latest BOS_FRAME <= i
    is_brk = (idx == v.bos_traj) | (idx == v.eos) | (idx == v.pad)
    last_brk = torch.where(is_brk, ar, neg).cummax(1).values
    off = ar - last_bf  # offset inside the current frame block
    in_block = (last_bf >= 0) & (last_bf > last_brk) & (off < cfg.frame_block)
    frame = (is_bf.cumsum(1) - 1).clamp(min=0)

    g0 = 1 + int(cfg.traj_slots)  # offset of image cell 0 inside a block
    cell = off - g0
    is_img = in_block & (cell >= 0)
    kind = torch.full_like(idx, KIND_OTHER)
    kind = torch.where(is_img, KIND_IMAGE, kind)
    kind = torch.where(in_block & (off == 0), KIND_BOS_FRAME, kind)
    if cfg.traj_slots:
        kind = torch.where(in_block & (off == 1), KIND_PAST_TRAJ, kind)
    after_bt = torch.zeros_like(is_bf)
    after_bt[:, 1:] = idx[:, :-1] == v.bos_traj
    kind = torch.where(~in_block & after_bt, KIND_FUTURE_TRAJ, kind)
    kind = torch.where(idx == v.bos_traj, KIND_BOS_TRAJ, kind)
    kind = torch.where(idx == v.eos, KIND_EOS, kind)
    kind = torch.where(idx == v.pad, KIND_PAD, kind)
    cell = torch.where(is_img, cell, 0)

    # the slot predicted at position i is off + 1 of its block; lag k's block starts at the
    # latest BOS_FRAME before lag k-1's block start
    nxt_ok = in_block & (off + 1 < cfg.frame_block)
    # with traj_history, BOS_TRAJ (which predicts the future trajectory) looks up the
    # past-trajectory slot (offset 1) of the latest input frame block (lag 1) and of the
    # blocks before it: one block later than the lags of a slot inside a block
    future_slot = (idx == v.bos_traj) if (cfg.traj_history and cfg.traj_slots) else None
    start, prev, prev_ok = last_bf, [], []
    for _ in range(cfg.history_frames):
        current = start
        start = torch.where(start >= 1, torch.gather(last_bf, 1, (start - 1).clamp(min=0)), -1)
        ok = nxt_ok & (start >= 0)
        tok = torch.gather(idx, 1, torch.where(ok, start + off + 1, 0))
        if future_slot is not None:
            fut_ok = future_slot & (current >= 0)
            tok = torch.where(fut_ok, torch.gather(idx, 1, torch.where(fut_ok, current + 1, 0)), tok)
            ok = ok | fut_ok
        prev.append(tok)
        prev_ok.append(ok)
    if cfg.history_frames:
        prev_t, ok_t = torch.stack(prev, -1), torch.stack(prev_ok, -1)
    else:
        prev_t, ok_t = idx.new_zeros(b, n, 0), torch.zeros(b, n, 0, dtype=torch.bool, device=idx.device)
    return dict(frame=frame, kind=kind, row=cell // cfg.grid_w, col=cell % cfg.grid_w, block_start=last_bf,
                prev=prev_t, prev_ok=ok_t)


# ---------------------------------------------------------------- the transformer


class KVCache:
    """Keys and values of every layer for the tokens seen so far, plus those tokens.

    ``k[l]``, ``v[l]``: (B, n_head, P, head_dim); ``tokens``: (B, P). The tokens are
    kept because the layout-derived positions of a new token depend on its prefix.
    """

    def __init__(self, n_layer: int):
        self.k: list[torch.Tensor | None] = [None] * n_layer
        self.v: list[torch.Tensor | None] = [None] * n_layer
        self.tokens: torch.Tensor | None = None

    def __len__(self) -> int:
        return 0 if self.tokens is None else self.tokens.shape[1]


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.n_head, self.n_embd = cfg.n_head, cfg.n_embd
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd, bias=cfg.bias)
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.attn_dropout = cfg.dropout_attn
        self.resid_dropout = nn.Dropout(cfg.dropout_resid)

    def forward(self, x: torch.Tensor, cache: KVCache | None = None, layer: int = 0) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.c_attn(x).split(self.n_embd, dim=2)
        # 'b n (h d) -> b h n d'
        q, k, v = (t.view(b, n, self.n_head, c // self.n_head).transpose(1, 2) for t in (q, k, v))
        past = 0
        if cache is not None:
            if cache.k[layer] is not None:
                past = cache.k[layer].shape[2]
                k = torch.cat([cache.k[layer], k], dim=2)
                v = torch.cat([cache.v[layer], v], dim=2)
            cache.k[layer], cache.v[layer] = k, v
        drop = self.attn_dropout if self.training else 0.0
        if past == 0:
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=True)
        elif n == 1:
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=drop)
        else:  # several new tokens after a cached prefix: new token j sees the prefix and new tokens <= j
            mask = torch.ones(n, past + n, dtype=torch.bool, device=x.device).tril(diagonal=past)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
        y = y.transpose(1, 2).contiguous().view(b, n, c)  # 'b h n d -> b n (h d)'
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, 4 * cfg.n_embd, bias=cfg.bias)
        self.c_proj = nn.Linear(4 * cfg.n_embd, cfg.n_embd, bias=cfg.bias)
        self.dropout = nn.Dropout(cfg.dropout_resid)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x))))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd, bias=cfg.bias)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor, cache: KVCache | None = None, layer: int = 0) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), cache, layer)
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    """``forward(idx (B, L)) -> logits (B, L, vocab_size)``; with a :class:`KVCache`,
    ``idx`` holds only the new tokens and the cache grows by L."""

    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.n_embd
        self.wte = nn.Embedding(cfg.vocab_size, d)  # token; tied with the output head
        self.wfe = nn.Embedding(cfg.max_frames, d)  # frame index in the window
        self.wke = nn.Embedding(N_KINDS, d)  # slot role
        self.wre = nn.Embedding(cfg.grid_h, d)  # grid row of an image token
        self.wce = nn.Embedding(cfg.grid_w, d)  # grid column of an image token
        # 'b l k d -> b l (k d)' -> d: the slot's history (module doc)
        self.hist = nn.Linear(cfg.history_frames * d, d, bias=False) if cfg.history_frames else None
        self.drop = nn.Dropout(cfg.dropout_emb)
        self.h = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d, bias=cfg.bias)
        self.lm_head = nn.Linear(d, cfg.vocab_size, bias=False)
        self.lm_head.weight = self.wte.weight  # weight tying
        # the trajectory prior (module doc): a buffer, not a parameter, so that neither the optimiser nor the
        # weight decay moves it; present in both phases' models so a pre-trained checkpoint loads as it is
        k = cfg.traj_vocab
        self.register_buffer("traj_prior_logp", torch.zeros(k, k) if cfg.traj_prior and k else None)
        self.traj_prior_folds: torch.Tensor | None = None  # training's cross-fitted tables (set_traj_prior_folds)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2: scaled init of the residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layer))

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_params(self, non_embedding: bool = True) -> int:
        """Parameter count; ``non_embedding`` leaves out the position-like tables (the
        token table stays: it is the output head's weight)."""
        n = sum(p.numel() for p in self.parameters())
        if non_embedding:
            n -= sum(e.weight.numel() for e in (self.wfe, self.wke, self.wre, self.wce))
        return n

    def flops_per_token(self, context: int) -> float:
        """Training FLOPs per token: 6 N (forward + backward of every weight matmul) plus
        the attention scores and weighted sum, 12 · n_layer · n_embd · context
        (PaLM appendix B / nanoGPT's estimate_mfu)."""
        c = self.cfg
        return 6.0 * self.num_params() + 12.0 * c.n_layer * c.n_embd * context

    def embed(self, idx: torch.Tensor, pos: dict[str, torch.Tensor]) -> torch.Tensor:
        """Input embeddings (B, L, d) of the token ids ``idx`` (B, L); ``pos``: the layout of
        those L positions (:func:`layout_positions` of the whole prefix, sliced to its last L)."""
        if int(pos["frame"].max()) >= self.cfg.max_frames:
            raise ContextTooLongError(f"window has {int(pos['frame'].max()) + 1} frames, model max_frames={self.cfg.max_frames}")
        x = self.wte(idx) + self.wfe(pos["frame"]) + self.wke(pos["kind"])
        img = (pos["kind"] == KIND_IMAGE).unsqueeze(-1)
        x = x + img * (self.wre(pos["row"]) + self.wce(pos["col"]))
        if self.hist is not None:
            h = pos["prev_ok"].unsqueeze(-1) * self.wte(pos["prev"])  # (B, L, k, d)
            x = x + h[:, :, 0] + self.hist(h.flatten(2))
        return self.drop(x)

    def forward(self, idx: torch.Tensor, cache: KVCache | None = None,
                prior_fold: torch.Tensor | None = None) -> torch.Tensor:
        """Token ids ``idx`` (B, L) int64 → next-token logits (B, L, vocab_size) float.

        With ``cache`` the L tokens continue the cached ones (positions ``len(cache)`` onwards)
        and the cache is extended; ``len(cache) + L`` must not exceed ``block_size``.
        ``prior_fold`` (B,) int64, training only: the fold of each window's recording, whose
        cross-fitted table (:meth:`set_traj_prior_folds`) replaces the trajectory prior."""
        past = len(cache) if cache is not None else 0
        total = past + idx.shape[1]
        if total > self.cfg.block_size:
            raise ContextTooLongError(f"context of {total} tokens exceeds the model's block size {self.cfg.block_size}")
        if int(idx.max()) >= self.cfg.vocab_size or int(idx.min()) < 0:
            raise WorldModelError(f"token ids in [{int(idx.min())}, {int(idx.max())}] outside the model's vocabulary [0, {self.cfg.vocab_size})")
        full = idx if past == 0 else torch.cat([cache.tokens, idx], dim=1)
        pos = {k: t[:, -idx.shape[1]:] for k, t in layout_positions(full, self.cfg).items()}
        x = self.embed(idx, pos)
        for i, block in enumerate(self.h):
            x = block(x, cache, i)
        if cache is not None:
            cache.tokens = full
        logits = self.lm_head(self.ln_f(x))
        if self.traj_prior_logp is not None and self.cfg.traj_slots:
            self._add_traj_prior(logits, full, pos["block_start"], prior_fold)
        return logits

    def set_traj_prior(self, logp: torch.Tensor) -> None:
        """Set the trajectory prior: ``logp`` (K, K) float, row ``p`` = log-probabilities of the
        future templates after past template ``p`` (:func:`models.gpt_train.fit_trajectory_prior`)."""
        if self.traj_prior_logp is None:
            raise WorldModelError("this model has no trajectory prior (GPTConfig.traj_prior is False)")
        logp = torch.as_tensor(logp, dtype=torch.float32)
        if logp.shape != self.traj_prior_logp.shape or not bool(torch.isfinite(logp).all()):
            raise WorldModelError(f"trajectory prior of shape {tuple(logp.shape)} (finite values needed); the model "
                                  f"has K={self.cfg.traj_vocab} templates, so ({self.cfg.traj_vocab}, "
                                  f"{self.cfg.traj_vocab})")
        self.traj_prior_logp.copy_(logp.to(self.traj_prior_logp.device))

    def set_traj_prior_folds(self, logp: torch.Tensor | None) -> None:
        """The cross-fitted trajectory priors used in training (``forward``'s ``prior_fold``):
        (F, K, K) log-probabilities, table ``f`` fitted without the recordings of fold ``f``;
        None removes them. Not saved in checkpoints: the trainer refits them from the data."""
        if logp is None:
            self.traj_prior_folds = None
            return
        if self.traj_prior_logp is None:
            raise WorldModelError("this model has no trajectory prior (GPTConfig.traj_prior is False)")
        logp = torch.as_tensor(logp, dtype=torch.float32)
        k = self.cfg.traj_vocab
        if logp.ndim != 3 or logp.shape[1:] != (k, k) or not bool(torch.isfinite(logp).all()):
            raise WorldModelError(f"cross-fitted trajectory priors of shape {tuple(logp.shape)} (finite values "
                                  f"needed); the model has K={k} templates, so (folds, {k}, {k})")
        self.traj_prior_folds = logp.to(self.traj_prior_logp.device)

    def _add_traj_prior(self, logits: torch.Tensor, full: torch.Tensor, last_bf: torch.Tensor,
                        prior_fold: torch.Tensor | None = None) -> None:
        """In place: at every BOS_TRAJ among the last L positions of ``full`` (those ``logits``
        (B, L, V) belong to), add the prior row of the past-trajectory token of the frame block
        before it to the trajectory ids' logits; with ``prior_fold`` (B,) the row of that
        window's cross-fitted table. ``last_bf`` (B, L): the layout's ``block_start`` of those
        positions. In place is safe for autograd: the head's backward does not read its own
        output."""
        v, n = self.cfg.vocab, logits.shape[1]
        at = full[:, -n:] == v.bos_traj
        if not bool(at.any()):
            return
        past = torch.gather(full, 1, (last_bf + 1).clamp(min=0, max=full.shape[1] - 1)) - v.traj_offset
        ok = at & (last_bf >= 0) & (past >= 0) & (past < v.traj_vocab)
        b, i = ok.nonzero(as_tuple=True)
        lo = v.traj_offset
        if prior_fold is None:
            rows = self.traj_prior_logp[past[b, i]]
        else:
            if self.traj_prior_folds is None:
                raise WorldModelError("prior_fold was given but no cross-fitted priors are set "
                                      "(GPT.set_traj_prior_folds)")
            rows = self.traj_prior_folds[prior_fold.to(past.device)[b], past[b, i]]
        logits[b, i, lo:lo + v.traj_vocab] += rows.to(logits.dtype)

    def configure_optimizer(self, weight_decay: float, lr: float, betas: tuple[float, float], device_type: str):
        """AdamW; weight decay on matrices only (not on norms, biases or embedding tables
        other than the tied token/head matrix)."""
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            (decay if p.dim() >= 2 and not name.startswith(("wfe", "wke", "wre", "wce")) else no_decay).append(p)
        groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
        extra = {"fused": True} if device_type == "cuda" else {}
        return torch.optim.AdamW(groups, lr=lr, betas=betas, **extra)


# ---------------------------------------------------------------- loss

COMPONENTS = ("image", "video", "traj")  # component ids 0, 1, 2; -1 = no loss (PAD, structural tokens)


def normalise_weights(weights: dict[str, float] | tuple[float, float, float]) -> torch.Tensor:
    """Loss weights (image, video, traj) → a convex combination (non-negative, sum 1)."""
    w = [float(weights[c]) for c in COMPONENTS] if isinstance(weights, dict) else [float(x) for x in weights]
    if len(w) != 3 or any(x < 0 or not math.isfinite(x) for x in w) or sum(w) <= 0:
        raise WorldModelError(f"loss weights {weights} must be 3 non-negative numbers (image, video, traj) with a positive sum")
    t = torch.tensor(w, dtype=torch.float64)
    return (t / t.sum()).float()


def template_soft_targets(templates, share: float, sigma_m: float) -> torch.Tensor:
    """Soft targets of the trajectory tokens, one row per true template: (K, K) float32
    rows summing to 1, ``(1 - share)`` on the template itself and ``share`` spread over all
    templates by a Gaussian kernel of their distance to it (the mean distance of matching
    waypoints, metres; ``sigma_m`` its width, the kernel includes the template itself).

    ``templates``: (K, N, 2) or (K, 2N) metres (the dataset's trajectory templates).
    Why: the K templates are points of one metric space, and a near miss is a better
    prediction than a far one. With ~15 training windows per template (3800 windows,
    K = 256 on the world-model build) hard one-hot targets let the model learn each
    template as an unrelated class and memorise the training drives (measured: top-1
    accuracy 0.41 on training windows, 0.07 on the test drives). This is label smoothing
    whose smoothing mass goes to the geometric neighbours instead of uniformly.
    """
    t = torch.tensor(templates, dtype=torch.float64)  # a copy: the dataset's arrays are read-only
    t = t.reshape(t.shape[0], -1, 2)
    if not 0.0 <= share <= 1.0 or not sigma_m > 0:
        raise WorldModelError(f"trajectory smoothing share {share} must be in [0, 1] and its width {sigma_m} m > 0")
    d = (t[:, None] - t[None]).norm(dim=-1).mean(-1)  # (K, K) mean waypoint distance, metres
    kernel = torch.exp(-0.5 * (d / sigma_m) ** 2)
    kernel = kernel / kernel.sum(1, keepdim=True)
    return ((1.0 - share) * torch.eye(t.shape[0], dtype=torch.float64) + share * kernel).float()


def weighted_loss(logits: torch.Tensor, targets: torch.Tensor, components: torch.Tensor,
                  weights: torch.Tensor, traj_targets: torch.Tensor | None = None,
                  traj_offset: int = 0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Convex combination of the per-component mean cross-entropies.

    ``logits``: (B, L, V); ``targets``: (B, L) next tokens; ``components``: (B, L)
    component id of each target (0 image, 1 video, 2 traj, -1 none: PAD and structural
    tokens carry no loss); ``weights``: (3,) from :func:`normalise_weights`. A component
    absent from the batch drops out and the others' weights are renormalised.
    ``traj_targets``: (K, K) soft targets of the trajectory tokens
    (:func:`template_soft_targets`; ids ``traj_offset + k``): the traj component's loss is
    then the cross-entropy against row ``k`` of the true template ``k`` (None = one-hot).
    Returns (loss, {component: (sum of CE, count)} as float64 tensors of shape (2,)); the
    reported sums are always the plain (one-hot) cross-entropy, so they stay comparable.
    """
    flat = logits.float().flatten(0, 1)
    ce = F.cross_entropy(flat, targets.flatten(), reduction="none")
    comp = components.flatten()
    fit = ce
    if traj_targets is not None:
        m = comp == 2
        if bool(m.any()):
            k = traj_targets.shape[0]
            logp = F.log_softmax(flat[m], dim=-1)[:, traj_offset:traj_offset + k]
            q = traj_targets.to(flat.device)[targets.flatten()[m] - traj_offset]
            fit = ce.clone()
            fit[m] = -(q * logp).sum(-1)
    total = logits.new_zeros((), dtype=torch.float32)
    wsum = logits.new_zeros((), dtype=torch.float32)
    parts: dict[str, torch.Tensor] = {}
    for i, name in enumerate(COMPONENTS):
        m = comp == i
        cnt = m.sum()
        s = (ce * m).sum()
        parts[name] = torch.stack([s.detach().double(), cnt.double()])
        if cnt > 0 and weights[i] > 0:
            total = total + weights[i] * (fit * m).sum() / cnt
            wsum = wsum + weights[i]
    if wsum == 0:  # nothing to learn from in this batch: a zero loss that still has a graph
        return logits.sum() * 0.0, parts
    return total / wsum, parts
