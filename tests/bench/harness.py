"""Benchmark harness: registered benchmarks return :class:`Figure` records.

A benchmark module is ``tests/bench/bench_<group>.py`` defining functions decorated
with :func:`register`. Each takes ``quick: bool`` (reduced budgets for CI) and returns
a list of figures. Every figure is compared with a baseline measured *in the same run*
(``baseline``), and ``ratio = value / baseline`` is reported; ``target`` is checked by
``target_op`` ("<=", ">=", "<", ">") against ``value`` or, with ``target_on="ratio"``,
against the ratio.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

REGISTRY: dict[str, list[Callable[[bool], list[Figure]]]] = {}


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

    @property
    def ratio(self) -> float | None:
        if self.baseline in (None, 0) or self.value is None:
            return None
        return float(self.value) / float(self.baseline)

    @property
    def met(self) -> bool | None:
        if self.target is None:
            return None
        x = self.ratio if self.target_on == "ratio" else self.value
        if x is None:
            return None
        return {
            "<=": x <= self.target,
            ">=": x >= self.target,
            "<": x < self.target,
            ">": x > self.target,
        }[self.target_op]

    def to_record(self) -> dict:
        d = dataclasses.asdict(self)
        d["ratio"] = self.ratio
        d["met"] = self.met
        return d


def register(group: str):
    """Register a benchmark function under ``group`` (``make bench BENCH=group``)."""

    def deco(fn: Callable[[bool], list[Figure]]):
        REGISTRY.setdefault(group, []).append(fn)
        return fn

    return deco
