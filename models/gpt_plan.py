"""Planning a GPT training run: which device, which size fits it, how long the run will
take, and how a wall-clock budget is shared by the two phases.

A plan is measured, not guessed: :func:`probe_phase` times a few optimizer steps and one
held-out batch of the real windows on the real device (on a throwaway copy of the model;
nothing is written). From those timings:

- the **estimate** of a phase is ``steps x step time + evaluations x evaluation time``;
- the **minimum budget** is one step and one held-out evaluation per phase (times
  :data:`models.gpt_loop.EVAL_MARGIN`): a smaller ``--max-time`` is refused before
  anything is written, with that minimum in the message;
- the **budget rule** (:func:`split_budget`): the whole run's budget is shared in
  proportion to the two phases' estimates, each phase getting at least its minimum; the
  second phase also gets whatever the first did not use. Each phase stops while its last
  evaluation still fits (:func:`models.gpt_loop.train`), so both phases always run and
  ``finetune/best.pt`` is always an evaluated checkpoint.

:func:`choose_gpu_size` picks the largest of the paper's sizes XS-XL that fits the GPU's
memory and :data:`GPU_TIME_S`, from probes of each candidate (the probing is injected, so
the choice is tested without a GPU).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from models.gpt import GPT, GPTConfig, WorldModelError, normalise_weights, weighted_loss
from models.gpt_data import WindowSampler, iterate_batches
from models.gpt_loop import EVAL_MARGIN, TrainConfig, device_dtype

log = logging.getLogger(__name__)

# The paper's sizes (Table 1), largest first: the candidates on a GPU.
GPU_SIZES = ("XL", "L", "M", "S", "XS")
# A GPU run's stated time: the largest size whose estimate fits this many seconds wins.
GPU_TIME_S = 3600.0
# Of the GPU's memory, a probe's peak may use at most this fraction (the rest is headroom
# for allocator fragmentation and evaluation batches).
GPU_MEMORY_FRACTION = 0.9


class BudgetError(WorldModelError):
    """A wall-clock budget too small for one step and one evaluation of each phase."""


@dataclass
class PhaseTiming:
    """Measured cost of one phase on the device: seconds per optimizer step and per full
    held-out evaluation; peak CUDA memory of the probe (bytes; None on a CPU)."""

    name: str
    steps: int
    eval_interval: int
    step_s: float
    eval_s: float
    peak_bytes: int | None = None

    @property
    def evaluations(self) -> int:
        return math.ceil(self.steps / max(1, self.eval_interval)) if self.eval_s > 0 else 0

    @property
    def estimate_s(self) -> float:
        return self.steps * self.step_s + self.evaluations * self.eval_s

    @property
    def minimum_s(self) -> float:
        """One step and one held-out evaluation, with the loop's evaluation margin."""
        return self.step_s + self.eval_s * EVAL_MARGIN


@dataclass
class FittedPhase:
    """Steps of one phase fitted to the data and the budget, and why that many."""

    name: str
    steps: int
    eval_interval: int
    data_steps: int | None  # the epochs asked for, in steps (None: no cap from the data)
    budget_steps: int | None  # what the phase's share of the budget holds (None: no budget)
    windows: int

    @property
    def limited_by(self) -> str:
        if self.budget_steps is not None and (self.data_steps is None or self.budget_steps < self.data_steps):
            return "budget"
        return "data" if self.data_steps is not None else "config"


@dataclass
class TrainPlan:
    """What a run will do, said before it starts (:meth:`describe`)."""

    size: str
    params: int
    device: str
    dtype: str
    batch_size: int
    phases: list[PhaseTiming]
    out_dir: str
    reason: str
    budget_s: float | None = None
    fitted: list[FittedPhase] | None = None  # steps fitted to the data and the budget (GPTTrainConfig.epochs)

    @property
    def estimate_s(self) -> float:
        return sum(p.estimate_s for p in self.phases)

    @property
    def minimum_s(self) -> float:
        return sum(p.minimum_s for p in self.phases)

    def check_budget(self) -> None:
        """Raise :class:`BudgetError` when the budget cannot hold one step and one evaluation per phase."""
        if self.budget_s is not None and self.budget_s < self.minimum_s:
            parts = ", ".join(f"{p.name}: a step {p.step_s:.1f} s + an evaluation {p.eval_s:.1f} s"
                              for p in self.phases)
            raise BudgetError(f"--max-time {self.budget_s:g} s is too small for one step and one held-out evaluation "
                              f"of each phase on {self.device} ({parts}): give at least --max-time "
                              f"{math.ceil(self.minimum_s)}")

    def describe(self) -> str:
        lines = [f"plan: GPT size {self.size} ({self.params / 1e6:.1f} M parameters) on {self.device} ({self.dtype}), "
                 f"batch {self.batch_size}; {self.reason}"]
        fitted = {f.name: f for f in self.fitted or []}
        for p in self.phases:
            lines.append(f"  {p.name}: {p.steps} steps x {p.step_s:.2f} s + {p.evaluations} held-out evaluations x "
                         f"{p.eval_s:.1f} s = about {fmt_s(p.estimate_s)}")
            f = fitted.get(p.name)
            if f is not None:
                lines[-1] += (f" (steps fitted: {f.windows} training windows, the epochs asked for are "
                              f"{f.data_steps} steps, the budget's share holds {f.budget_steps}; "
                              f"limited by the {f.limited_by})")
        tail = f"  estimated {fmt_s(self.estimate_s)} in all (timed on {self.device} just now)"
        if self.budget_s is not None:
            b = split_budget(self.budget_s, self.phases)
            tail += f"; budget {fmt_s(self.budget_s)} (phases {fmt_s(b[0])} + the rest)"
            if self.estimate_s > self.budget_s:
                tail += ": the budget will cut the run short, each phase ends with an evaluated best.pt"
        lines.append(tail)
        lines.append(f"  checkpoints: {self.out_dir}/pretrain/ and {self.out_dir}/finetune/ (best.pt, last.pt; "
                     f"a re-run resumes)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "estimate_s": self.estimate_s, "minimum_s": self.minimum_s}


def fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def split_budget(total_s: float, phases: list[PhaseTiming]) -> list[float]:
    """Each phase's share of a whole-run budget (seconds): in proportion to the phases'
    estimates, at least each phase's minimum, and never so much that a later phase keeps
    less than its own minimum. The last phase's figure is what it gets when every earlier
    phase uses its whole share; at run time it gets what is actually left."""
    est = [max(p.estimate_s, 1e-9) for p in phases]
    out, left = [], total_s
    for i, p in enumerate(phases):
        later_min = sum(q.minimum_s for q in phases[i + 1:])
        share = total_s * est[i] / sum(est)
        share = max(p.minimum_s, min(share, left - later_min))
        out.append(share)
        left -= share
    return out


def fit_phase_steps(timings: list[PhaseTiming], windows: list[int], epochs: tuple[float, ...] | None,
                    windows_per_step: list[int], budget_s: float | None, shares: tuple[float, ...],
                    evals_per_phase: int = 6, min_interval: int = 10,
                    safety: float = 0.92) -> list[FittedPhase]:
    """Steps of each phase from its data and its share of the budget, so that a phase's
    learning-rate schedule (warm-up, cosine to the floor) ends when its time does instead of
    being cut off at a high rate.

    ``timings``: the probed phases (seconds per step and per held-out evaluation);
    ``windows``: training windows per phase; ``epochs``: passes over them per phase (None =
    each probed phase's ``steps``); ``windows_per_step``: batch x accumulation x ranks;
    ``budget_s``: the whole run's seconds (None = no budget), shared by ``shares`` (summing
    to 1); each phase evaluates about ``evals_per_phase`` times, every ``min_interval``
    steps at the most often. ``safety``: the fraction of a share planned for steps and
    evaluations (the rest absorbs checkpoint writes and the slower first steps). Returns
    one :class:`FittedPhase` per phase, at least one step each."""
    if epochs is not None and len(epochs) != len(timings):
        raise WorldModelError(f"epochs {epochs} name {len(epochs)} phases, the run has {len(timings)}")
    if budget_s is not None and (len(shares) != len(timings) or abs(sum(shares) - 1.0) > 1e-6):
        raise WorldModelError(f"budget shares {shares} must be one per phase and sum to 1")
    out = []
    for i, t in enumerate(timings):
        data = (max(1, math.ceil(epochs[i] * windows[i] / max(1, windows_per_step[i]))) if epochs is not None
                else None)
        budget = None
        if budget_s is not None:
            # one evaluation every `interval` steps plus the closing one, with the loop's margin
            room = safety * budget_s * shares[i] - t.eval_s * (evals_per_phase + EVAL_MARGIN)
            budget = max(1, int(room / max(t.step_s, 1e-9)))
        # the configured steps stand in for the data's cap when no epochs are asked for
        steps = min(x for x in (data if epochs is not None else t.steps, budget) if x is not None)
        interval = max(min(min_interval, steps), math.ceil(steps / evals_per_phase))
        out.append(FittedPhase(t.name, int(steps), int(interval), data, budget, int(windows[i])))
    return out


# ---------------------------------------------------------------- measuring


def probe_phase(name: str, model_cfg: GPTConfig, cfg: TrainConfig, train_source, val_source,
                timed_steps: int = 2) -> PhaseTiming:
    """Time ``timed_steps`` optimizer steps (after one warm-up step) and one held-out batch
    on a fresh model, the device and dtype of ``cfg``; the evaluation time is that batch
    times the number of held-out batches. Nothing is written. A CUDA out-of-memory error
    propagates (``torch.cuda.OutOfMemoryError``)."""
    dev, dt = device_dtype(cfg, 0)
    torch.manual_seed(cfg.seed)
    model = GPT(model_cfg).to(dev)
    opt = model.configure_optimizer(cfg.weight_decay, cfg.lr, (cfg.beta1, cfg.beta2), dev.type)
    autocast = (lambda: torch.autocast(device_type=dev.type, dtype=dt)) if dt != torch.float32 else contextlib.nullcontext
    weights = normalise_weights(cfg.loss_weights).to(dev)
    sampler = WindowSampler(train_source, cfg.batch_size, cfg.seed, shuffle_buffer=min(cfg.shuffle_buffer, 256))
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def one_step() -> None:
        for _ in range(cfg.grad_accum):
            x, c, *_ = sampler.next_batch()
            x, c = x.to(dev), c.to(dev).long()
            with autocast():
                logits = model(x[:, :-1])
            loss, _ = weighted_loss(logits, x[:, 1:], c[:, 1:], weights)
            (loss / cfg.grad_accum).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    model.train()
    one_step()  # warm-up: allocator, kernels, the token cache
    sync()
    t0 = time.perf_counter()
    for _ in range(timed_steps):
        one_step()
    sync()
    step_s = (time.perf_counter() - t0) / timed_steps
    eval_s = 0.0
    if val_source is not None:
        n = sum(1 for _ in iterate_batches(val_source, cfg.eval_batch_size, cfg.eval_batches))
        model.eval()
        with torch.no_grad():
            x, _ = next(iterate_batches(val_source, cfg.eval_batch_size, 1))
            sync()
            t0 = time.perf_counter()
            with autocast():
                model(x[:, :-1].to(dev))
            sync()
            eval_s = (time.perf_counter() - t0) * n
    peak = int(torch.cuda.max_memory_allocated(dev)) if dev.type == "cuda" else None
    return PhaseTiming(name, cfg.max_steps, cfg.eval_interval, step_s, eval_s, peak)


# ---------------------------------------------------------------- choosing the size on a GPU


@dataclass
class SizeTrial:
    size: str
    fits: bool
    why: str
    phases: list[PhaseTiming] | None = None


def choose_gpu_size(probe: Callable[[str], list[PhaseTiming]], memory_bytes: int, time_s: float = GPU_TIME_S,
                    sizes: tuple[str, ...] = GPU_SIZES) -> tuple[str, list[SizeTrial]]:
    """The largest of ``sizes`` whose probe neither runs out of memory nor peaks above
    :data:`GPU_MEMORY_FRACTION` of ``memory_bytes``, and whose estimate fits ``time_s``.

    ``probe(size)`` returns the size's phase timings (raising ``torch.cuda.OutOfMemoryError``
    when it does not fit). When none fits, the smallest size is chosen anyway (the budget
    then cuts its steps). Returns the size and every trial, for the plan's reason."""
    trials: list[SizeTrial] = []
    for size in sizes:
        try:
            phases = probe(size)
        except torch.cuda.OutOfMemoryError:
            trials.append(SizeTrial(size, False, "out of memory"))
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            continue
        if torch.cuda.is_available():
            torch.cuda.empty_cache()  # the probe's model is gone; give its memory back before the next
        peak = max((p.peak_bytes or 0) for p in phases)
        est = sum(p.estimate_s for p in phases)
        if peak > GPU_MEMORY_FRACTION * memory_bytes:
            trials.append(SizeTrial(size, False, f"peak {peak / 2**30:.1f} GiB of {memory_bytes / 2**30:.1f}", phases))
        elif est > time_s:
            trials.append(SizeTrial(size, False, f"about {fmt_s(est)} > {fmt_s(time_s)}", phases))
        else:
            trials.append(SizeTrial(size, True, f"about {fmt_s(est)}, peak {peak / 2**30:.1f} GiB", phases))
            return size, trials
    return sizes[-1], trials


def trials_reason(size: str, trials: list[SizeTrial], time_s: float) -> str:
    tried = "; ".join(f"{t.size}: {t.why}" for t in trials)
    ok = any(t.fits for t in trials)
    head = (f"the largest size that fits this GPU and {fmt_s(time_s)}" if ok
            else f"no size fits {fmt_s(time_s)}, so the smallest, cut short by the budget")
    return f"{size} is {head} ({tried})"
