"""Benchmark harness: registered benchmarks return :class:`Figure` records.

A benchmark module is ``tests/bench/bench_<group>.py`` defining functions decorated
with :func:`register`. Each takes ``quick: bool`` (reduced budgets for CI) and returns
a list of figures. Registration declares, per function, the figure names it always
writes (``figures``), those it writes only when an optional dependency is present
(``optional``), and the modules it measures (``sources``: files or folders; the bench
module itself is always one) — :mod:`tests.bench.provenance` follows their imports to
tell when a stored record no longer describes the code.

Judging a figure:

- ``baselines``: the competitors (name -> value, every one measured in the same run)
  that the figure claims to beat, with ``better`` ("lower" / "higher") saying which way
  is good. The figure is judged against the **best** of them: it beats them when it is
  better than the best by more than ``margin`` (a fraction of the best's value; 0 =
  strictly better). ``baseline`` / ``baseline_name`` / ``ratio`` then describe that best
  competitor; the weaker ones stay in the record as context.
- ``baseline`` / ``baseline_name`` without ``baselines``: a reference that is not a
  competitor (an oracle, a ceiling, the same method without one part); ``ratio = value /
  baseline`` is reported and nothing is judged by it.
- ``target`` (``target_op`` "<=", ">=", "<", ">") on ``value`` or, with
  ``target_on="ratio"``, on the ratio.

``met`` is True when every judgement the figure has passes (its target and beating its
best competitor), False when one fails — a figure that loses to its best competitor
reads **no** whatever else it beats — and None when it has neither.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

OPS = {"<=": lambda x, t: x <= t, ">=": lambda x, t: x >= t, "<": lambda x, t: x < t, ">": lambda x, t: x > t}


@dataclass
class Figure:
    name: str
    value: float
    unit: str
    baseline: float | None = None
    baseline_name: str | None = None
    target: float | None = None
    target_op: str = "<="
    target_on: str = "value"  # "value" or "ratio"
    note: str = ""
    baselines: dict[str, float] = field(default_factory=dict)
    better: str | None = None  # "lower" or "higher"; required with baselines
    margin: float = 0.0

    def __post_init__(self):
        if self.target_op not in OPS:
            raise ValueError(f"figure {self.name}: target_op {self.target_op!r} is not one of {sorted(OPS)}")
        if self.target_on not in ("value", "ratio"):
            raise ValueError(f"figure {self.name}: target_on must be 'value' or 'ratio'")
        if self.baselines:
            if self.better not in ("lower", "higher"):
                raise ValueError(f"figure {self.name}: competitors need better='lower' or 'higher'")
            if self.baseline is not None:
                raise ValueError(f"figure {self.name}: give competitors (baselines) or one reference "
                                 "(baseline), not both")
            self.baselines = {k: float(v) for k, v in self.baselines.items()}
            name, value = self.best_competitor
            self.baseline, self.baseline_name = value, name

    @property
    def best_competitor(self) -> tuple[str | None, float | None]:
        """(name, value) of the strongest competitor with a finite value."""
        finite = {k: v for k, v in self.baselines.items() if math.isfinite(v)}
        if not finite:
            return None, None
        pick = min if self.better == "lower" else max
        name = pick(finite, key=finite.get)
        return name, finite[name]

    @property
    def ratio(self) -> float | None:
        if self.baseline in (None, 0) or self.value is None:
            return None
        return float(self.value) / float(self.baseline)

    @property
    def beats_best(self) -> bool | None:
        """Better than the best competitor by ``margin``; None without competitors."""
        if not self.baselines:
            return None
        _, best = self.best_competitor
        if best is None:
            return None
        v = float(self.value)
        if self.better == "lower":
            return v < best and v <= best - self.margin * abs(best)
        return v > best and v >= best + self.margin * abs(best)

    @property
    def target_met(self) -> bool | None:
        if self.target is None:
            return None
        x = self.ratio if self.target_on == "ratio" else self.value
        if x is None:
            return None
        return bool(OPS[self.target_op](x, self.target))

    @property
    def met(self) -> bool | None:
        verdicts = [v for v in (self.target_met, self.beats_best) if v is not None]
        if not verdicts:
            return None
        return all(verdicts)

    def to_record(self) -> dict:
        d = dataclasses.asdict(self)
        d["ratio"] = self.ratio
        d["beats_best"] = self.beats_best
        d["target_met"] = self.target_met
        d["met"] = self.met
        return d


@dataclass
class Bench:
    """One registered benchmark function and what it declares."""

    fn: Callable[[bool], list[Figure]]
    figures: tuple[str, ...]
    optional: tuple[str, ...]
    needs: tuple[str, ...]  # reference samples under ../shared/data it reads


@dataclass
class Group:
    """A benchmark group: its functions, and the modules they measure."""

    name: str
    benches: list[Bench] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)

    @property
    def figures(self) -> list[str]:
        return [f for b in self.benches for f in b.figures]

    @property
    def optional(self) -> list[str]:
        return [f for b in self.benches for f in b.optional]


REGISTRY: dict[str, list[Callable[[bool], list[Figure]]]] = {}
GROUPS: dict[str, Group] = {}


def register(group: str, *, figures: list[str] | tuple[str, ...], sources: list[str] | tuple[str, ...],
             optional: list[str] | tuple[str, ...] = (), needs: list[str] | tuple[str, ...] = ()):
    """Register a benchmark function under ``group`` (``make bench BENCH=group``).

    ``figures``: the names it always returns; ``optional``: names it returns only when an
    optional dependency is installed; ``sources``: repo-relative files or folders it
    measures (their imports are followed; the bench module is added); ``needs``: the
    reference samples (``../shared/data/<name>``) it reads: without them it returns
    nothing (and its quick test skips)."""

    def deco(fn: Callable[[bool], list[Figure]]):
        REGISTRY.setdefault(group, []).append(fn)
        g = GROUPS.setdefault(group, Group(group))
        g.benches.append(Bench(fn, tuple(figures), tuple(optional), tuple(needs)))
        module = "tests/bench/" + fn.__module__.rsplit(".", 1)[-1] + ".py"
        g.sources += [s for s in (*sources, module) if s not in g.sources]
        return fn

    return deco
