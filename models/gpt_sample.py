"""Decoding with the world model (:class:`models.gpt.GPT`): the future-trajectory template
of the last input frame (greedy or sampled, and its probabilities over the K templates) and
future frames, each token restricted to the ids the DESIGN.md layout allows at its slot.

:class:`Sampler` runs the prefix once and then one token per step through a KV cache;
``use_cache=False`` re-runs the whole prefix every step (the same numbers, for tests and
the speed benchmark).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from models.gpt import GPT, KVCache


def _restrict(logits: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
    """Keep logits of ids in [lo, hi) (the grammar of the layout), −inf elsewhere."""
    out = torch.full_like(logits, float("-inf"))
    out[..., lo:hi] = logits[..., lo:hi]
    return out


def sample_logits(logits: torch.Tensor, temperature: float = 1.0, top_k: int | None = None,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, V) logits → (B,) ids; temperature 0 = argmax."""
    if temperature <= 0:
        return logits.argmax(-1)
    logits = logits / temperature
    if top_k is not None and top_k < logits.shape[-1]:
        kth = torch.topk(logits, top_k, dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    return torch.multinomial(F.softmax(logits.float(), dim=-1), 1, generator=generator).squeeze(-1)


class Sampler:
    """KV-cached decoding of the trajectory token and of future frames.

    ``prime(prefix (B, P))`` runs the prefix once; ``step`` feeds one token and returns
    the next-token logits (B, V). Without a cache (``use_cache=False``) every step
    re-runs the whole prefix: the same numbers, O(P) times the work. Priming puts the
    model in eval mode (no dropout).
    """

    def __init__(self, model: GPT, use_cache: bool = True):
        self.model, self.use_cache = model, use_cache
        self.cache: KVCache | None = None
        self.tokens: torch.Tensor | None = None
        self.logits: torch.Tensor | None = None

    @torch.no_grad()
    def prime(self, prefix: torch.Tensor) -> torch.Tensor:
        self.model.eval()
        self.cache = KVCache(self.model.cfg.n_layer) if self.use_cache else None
        self.tokens = prefix
        self.logits = self.model(prefix, self.cache)[:, -1]
        return self.logits

    @torch.no_grad()
    def step(self, token: torch.Tensor) -> torch.Tensor:
        """Append ``token`` (B,) and return the logits (B, V) for the token after it."""
        token = token.view(-1, 1).to(self.tokens)
        self.tokens = torch.cat([self.tokens, token], dim=1)
        if self.use_cache:
            self.logits = self.model(token, self.cache)[:, -1]
        else:
            self.logits = self.model(self.tokens)[:, -1]
        return self.logits

    def draw(self, lo: int, hi: int, temperature: float, top_k: int | None,
             generator: torch.Generator | None) -> torch.Tensor:
        """Sample the next token restricted to ids [lo, hi) from the current logits."""
        return sample_logits(_restrict(self.logits, lo, hi), temperature, top_k, generator)


@torch.no_grad()
def sample_trajectory(model: GPT, context: torch.Tensor, temperature: float = 0.0, top_k: int | None = None,
                      use_cache: bool = True, generator: torch.Generator | None = None) -> torch.Tensor:
    """Future-trajectory template of the last input frame.

    ``context``: (B, P) the input frame blocks (DESIGN.md layout, up to and excluding
    BOS_TRAJ). Returns (B,) template indices in [0, K) (temperature 0 = most likely).
    """
    v = model.cfg.vocab
    s = Sampler(model, use_cache)
    s.prime(context)
    s.step(torch.full((context.shape[0],), v.bos_traj, dtype=context.dtype, device=context.device))
    tok = s.draw(v.traj_offset, v.traj_offset + v.traj_vocab, temperature, top_k, generator)
    return tok - v.traj_offset


@torch.no_grad()
def trajectory_probabilities(model: GPT, context: torch.Tensor, use_cache: bool = True) -> torch.Tensor:
    """(B, K) probabilities of the future-trajectory templates of the last input frame,
    after the input frame blocks ``context`` (B, P) (as :func:`sample_trajectory`; its
    greedy template is the argmax of these)."""
    v = model.cfg.vocab
    s = Sampler(model, use_cache)
    s.prime(context)
    logits = s.step(torch.full((context.shape[0],), v.bos_traj, dtype=context.dtype, device=context.device))
    return F.softmax(logits[:, v.traj_offset:v.traj_offset + v.traj_vocab].float(), dim=-1)


@torch.no_grad()
def sample_frames(model: GPT, prefix: torch.Tensor, n_frames: int = 1, temperature: float = 1.0,
                  top_k: int | None = None, past_templates: torch.Tensor | None = None,
                  use_cache: bool = True, generator: torch.Generator | None = None) -> torch.Tensor:
    """Generate ``n_frames`` future frames after ``prefix`` (B, P).

    Each frame is ``BOS_FRAME [past_traj] img[0..T)``: BOS_FRAME is written by the
    layout, the past-trajectory slot (``traj_slots`` models) is taken from
    ``past_templates`` (B, n_frames) when given or sampled among trajectory tokens, and
    image tokens are sampled among image codes. Returns (B, n_frames, T) image tokens.
    """
    cfg, v = model.cfg, model.cfg.vocab
    b = prefix.shape[0]
    s = Sampler(model, use_cache)
    s.prime(prefix)
    frames = []
    for j in range(n_frames):
        s.step(torch.full((b,), v.bos_frame, dtype=prefix.dtype, device=prefix.device))
        if cfg.traj_slots:
            if past_templates is not None:
                tok = past_templates[:, j].to(prefix) + v.traj_offset
            else:
                tok = s.draw(v.traj_offset, v.traj_offset + v.traj_vocab, temperature, top_k, generator)
            s.step(tok)
        cells = []
        for t in range(cfg.tokens_per_frame):
            tok = s.draw(0, v.image_vocab, temperature, top_k, generator)
            cells.append(tok)
            if t + 1 < cfg.tokens_per_frame or j + 1 < n_frames:
                s.step(tok)
            else:  # the last token: append it without running the model for its successor
                s.tokens = torch.cat([s.tokens, tok.view(-1, 1)], dim=1)
        frames.append(torch.stack(cells, dim=1))
    return torch.stack(frames, dim=1)
