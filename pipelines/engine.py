"""The stage DAG: stages, pipeline validation, content-addressed cache keys, slicing.

A :class:`Stage` declares a name, a version, named inputs and outputs, a frozen config
dataclass and a scope (``"recording"``: runs once per recording; ``"global"``: runs
once for the build, e.g. training on the train split). Inputs are the names of other
stages' outputs, or :data:`RAW` for the raw recording itself.

Cache key of a stage run (hex sha256, see :func:`Planner.key`)::

    hash(stage name, stage version, its config, the build seed,
         the keys of the runs that produced its inputs,
         the recording's fingerprint if it reads RAW)

A global stage reading a per-recording output sees the recordings of the splits in
``Stage.splits`` only (``None`` = all), so e.g. adding a test recording does not
change the key of a stage trained on the train split. Same key → same bytes, so a hit
skips the run. Outputs live at ``<workdir>/cache/<stage>/<key>/<output>/``.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pipelines.config import to_plain
from pipelines.contracts.errors import PipelineError

RAW = "recording"
SCOPES = ("recording", "global")


@dataclass(frozen=True)
class NoConfig:
    """Config of a stage without parameters."""


@dataclass
class StageResult:
    """What a stage run reports besides its files (stored with the output, in the manifest).

    ``counts``/``metrics``: numbers; ``models``: ``{name: sha256}`` of every model or
    checkpoint used; ``provenance``: ``{label column: where it came from}``;
    ``warnings``: messages a user should see. Must be deterministic (no timings).
    """

    counts: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    models: dict[str, str] = field(default_factory=dict)
    provenance: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return to_plain(dataclasses.asdict(self))

    @classmethod
    def coerce(cls, value: StageResult | dict | None) -> StageResult:
        if value is None:
            return cls()
        if isinstance(value, StageResult):
            return value
        return cls(**value)


class Stage(abc.ABC):
    """Base class of a DAG stage. Subclasses set the class attributes and implement ``run``."""

    name: ClassVar[str]
    version: ClassVar[str] = "1"
    scope: ClassVar[str] = "recording"
    inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[str, ...]] = ()
    Config: ClassVar[type] = NoConfig
    # Global stages: splits whose per-recording inputs they read (None = all).
    splits: ClassVar[tuple[str, ...] | None] = None
    # Torch is seeded and its thread count fixed only for stages that use it.
    uses_torch: ClassVar[bool] = False
    description: ClassVar[str] = ""

    @abc.abstractmethod
    def run(self, ctx) -> StageResult | dict | None:
        """Compute the outputs into ``ctx.output(name)``; return counts, metrics, model hashes."""

    def key_material(self, config, base_dir: Path) -> Any:
        """Cache-key content that lives outside the config, e.g. the sha256 of a model file a
        config path points to (so replacing the file re-runs the stage); None = nothing.
        ``config``: this stage's config section; ``base_dir``: where relative paths resolve."""
        return None

    def __repr__(self) -> str:
        return f"<Stage {self.name} v{self.version} {self.scope}>"


class Pipeline:
    """A validated DAG of stages.

    Construction checks: unique stage names, known scopes, outputs produced by one
    stage only, every input produced by some stage (or RAW), and no cycles. Errors
    name the stages involved.
    """

    def __init__(self, stages: Iterable[Stage]):
        self.stages: list[Stage] = list(stages)
        names = [s.name for s in self.stages]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise PipelineError(f"duplicate stage names: {', '.join(dup)}")
        self.by_name = {s.name: s for s in self.stages}
        self.producer: dict[str, Stage] = {}
        for s in self.stages:
            if s.scope not in SCOPES:
                raise PipelineError(f"stage '{s.name}' has scope {s.scope!r}; expected one of {SCOPES}")
            if not s.outputs:
                raise PipelineError(f"stage '{s.name}' declares no outputs")
            for o in s.outputs:
                if o == RAW:
                    raise PipelineError(f"stage '{s.name}' declares the reserved output name '{RAW}'")
                if o in self.producer:
                    raise PipelineError(
                        f"output '{o}' is produced by both '{self.producer[o].name}' and '{s.name}'"
                    )
                self.producer[o] = s
        for s in self.stages:
            if s.scope == "global" and RAW in s.inputs:
                raise PipelineError(f"global stage '{s.name}' cannot read '{RAW}' directly")
            for i in s.inputs:
                if i != RAW and i not in self.producer:
                    raise PipelineError(f"stage '{s.name}' needs input '{i}', which no stage produces")
        self.order = self._toposort()

    def upstream(self, stage: Stage) -> list[Stage]:
        """Stages producing ``stage``'s inputs (direct parents), in input order."""
        seen, out = set(), []
        for i in stage.inputs:
            if i == RAW:
                continue
            p = self.producer[i]
            if p.name not in seen:
                seen.add(p.name)
                out.append(p)
        return out

    def _toposort(self) -> list[Stage]:
        state: dict[str, int] = {}
        order: list[Stage] = []

        def visit(s: Stage, path: list[str]):
            st = state.get(s.name, 0)
            if st == 1:
                cyc = path[path.index(s.name):] + [s.name]
                raise PipelineError(f"cycle between stages: {' -> '.join(cyc)}")
            if st == 2:
                return
            state[s.name] = 1
            for p in self.upstream(s):
                visit(p, path + [s.name])
            state[s.name] = 2
            order.append(s)

        for s in self.stages:  # declaration order breaks ties: deterministic
            visit(s, [])
        return order

    def descendants(self, names: Iterable[str]) -> set[str]:
        out = set(names)
        changed = True
        while changed:
            changed = False
            for s in self.order:
                if s.name not in out and any(p.name in out for p in self.upstream(s)):
                    out.add(s.name)
                    changed = True
        return out

    def ancestors(self, names: Iterable[str]) -> set[str]:
        out: set[str] = set()
        todo = list(names)
        while todo:
            s = self.by_name[todo.pop()]
            for p in self.upstream(s):
                if p.name not in out:
                    out.add(p.name)
                    todo.append(p.name)
        return out

    def check_names(self, names: Iterable[str], flag: str) -> None:
        for n in names:
            if n not in self.by_name:
                raise PipelineError(f"{flag} {n}: no such stage (stages: {', '.join(self.by_name)})")

    def config_classes(self) -> dict[str, type]:
        return {s.name: s.Config for s in self.stages}


def digest(*parts: Any) -> str:
    blob = json.dumps(to_plain(list(parts)), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def seed_for(base_seed: int, recording: str | None, stage: str) -> int:
    """Deterministic 32-bit seed of one (recording, stage) run."""
    return int(digest("seed", base_seed, recording or "", stage)[:8], 16)


@dataclass(frozen=True)
class Run:
    """One run of a stage by its cache key: a (stage, recording) pair, recording None for
    global stages."""

    stage: str
    recording: str | None
    key: str

    @property
    def label(self) -> str:
        return f"{self.stage}[{self.recording}]" if self.recording else self.stage


@dataclass(frozen=True)
class Task(Run):
    """A run to consider, with the runs it reads: ``inputs`` maps each input name to the
    producing :class:`Run` (``{recording: Run}`` for a global stage reading a per-recording
    output), resolved once by the :class:`Planner`."""

    inputs: dict[str, Run | dict[str, Run]] = field(default_factory=dict, compare=False, hash=False)

    def input_runs(self) -> list[Run]:
        """Every distinct run this task reads, in input order."""
        out: list[Run] = []
        for v in self.inputs.values():
            for u in (v.values() if isinstance(v, dict) else (v,)):
                if u not in out:
                    out.append(u)
        return out


class Planner:
    """Computes cache keys of every task from the config and the registry."""

    def __init__(self, pipeline: Pipeline, config, registry, base_dir: Path | None = None):
        self.pipeline = pipeline
        self.config = config
        self.registry = registry
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        self._keys: dict[tuple[str, str | None], str] = {}

    def recordings_for(self, stage: Stage, producer: Stage) -> list[str]:
        """Recordings whose ``producer`` outputs a global ``stage`` reads."""
        if stage.splits is None:
            return self.registry.ids
        return self.registry.split_ids(*stage.splits)

    def upstream_runs(self, stage: Stage, recording: str | None,
                      exclude: frozenset[str] = frozenset()) -> dict[str, Run | dict[str, Run]]:
        """``{producer name: its Run}`` that a run of ``stage`` reads, in input order: the
        global producer's run, the same recording's run, or (a global stage reading a
        per-recording output) ``{recording: Run}`` over its splits, minus ``exclude``.
        The one place where scopes decide which runs a stage reads."""
        out: dict[str, Run | dict[str, Run]] = {}
        for p in self.pipeline.upstream(stage):
            if p.scope == "global":
                out[p.name] = Run(p.name, None, self.key(p, None, exclude))
            elif stage.scope == "recording":
                out[p.name] = Run(p.name, recording, self.key(p, recording, exclude))
            else:
                recs = [r for r in self.recordings_for(stage, p) if r not in exclude]
                out[p.name] = {r: Run(p.name, r, self.key(p, r, exclude)) for r in recs}
        return out

    def key(self, stage: Stage, recording: str | None, exclude: frozenset[str] = frozenset()) -> str:
        memo = (stage.name, recording)
        if not exclude and memo in self._keys:
            return self._keys[memo]
        parts: list[Any] = [
            "stage", stage.name, stage.version, to_plain(self.config.stages[stage.name]),
            self.config.build.seed,
        ]
        if RAW in stage.inputs:
            parts.append(["fingerprint", self.registry.get(recording).fingerprint])
        extra = stage.key_material(self.config.stages[stage.name], self.base_dir)
        if extra is not None:
            parts.append(["extra", extra])
        for name, run in self.upstream_runs(stage, recording, exclude).items():
            if isinstance(run, dict):
                parts.append([name, [[r, u.key] for r, u in run.items()]])
            else:
                parts.append([name, run.key])
        k = digest(*parts)[:24]
        if not exclude:
            self._keys[memo] = k
        return k

    def task(self, stage: Stage, recording: str | None, exclude: frozenset[str] = frozenset()) -> Task:
        """The task of ``stage`` on ``recording`` (None: global) with its input runs."""
        up = self.upstream_runs(stage, recording, exclude)
        inputs = {name: up[self.pipeline.producer[name].name] for name in stage.inputs if name != RAW}
        return Task(stage.name, recording, self.key(stage, recording, exclude), inputs)

    def tasks(self, stage: Stage, exclude: frozenset[str] = frozenset()) -> list[Task]:
        if stage.scope == "global":
            return [self.task(stage, None, exclude)]
        return [self.task(stage, r, exclude) for r in self.registry.ids if r not in exclude]


def select_stages(pipeline: Pipeline, only=(), from_=(), force=()) -> tuple[list[Stage], set[str]]:
    """Slicing: which stages to consider and which to force.

    ``only``: exactly these stages (their inputs must be cached); ``from_``: these and
    everything downstream; ``force``: re-run these and everything downstream even if
    cached. Returns (stages in order, names forced).
    """
    pipeline.check_names(only, "--only")
    pipeline.check_names(from_, "--from")
    pipeline.check_names(force, "--force")
    names = {s.name for s in pipeline.order}
    if only:
        names = set(only)
    if from_:
        names &= pipeline.descendants(from_)
        if not names:
            raise PipelineError(f"--only {', '.join(only)} with --from {', '.join(from_)}: none of the --only "
                                "stages is at or after the --from stages, so nothing would run")
    forced = pipeline.descendants(force) & names if force else set()
    return [s for s in pipeline.order if s.name in names], forced
