"""Progress that suits where it goes: a tqdm bar in a terminal, a log line every few
seconds otherwise.

A redrawn bar written into a log file is kilobytes of carriage returns per stage; when
stderr is not a terminal (a CI log, ``nohup``, ``2> build.log``), :func:`progress_bar`
returns a :class:`LineProgress` instead, which logs one line per ``interval_s`` (count,
rate, ETA) and one when it ends.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator

log = logging.getLogger("d3nav.progress")

# Seconds between two log lines of one piece of work.
LOG_INTERVAL_S = 10.0


def is_terminal() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # a closed or replaced stderr
        return False


class LineProgress:
    """``update(n)`` / ``close()`` like a tqdm bar, but logged: ``desc: 40/200 frames (8.1
    frames/s, ETA 20 s)`` at most every ``interval_s`` seconds, and ``desc: 200 frames in
    24.7 s`` at the end."""

    def __init__(self, total: int | None, desc: str = "", unit: str = "it", interval_s: float = LOG_INTERVAL_S,
                 clock=time.monotonic, initial: int = 0):
        self.total, self.desc, self.unit, self.interval_s, self.clock = total, desc, unit, interval_s, clock
        # a resumed run starts at ``initial`` of ``total``: its rate and ETA count this run's work only
        self.n = self.initial = initial
        self.t0 = self.last = clock()
        self.closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self.clock()
        if now - self.last >= self.interval_s:
            self.last = now
            rate = (self.n - self.initial) / max(now - self.t0, 1e-9)
            of = f"/{self.total}" if self.total else ""
            eta = (f", ETA {(self.total - self.n) / rate:.0f} s" if self.total and rate > 0 else "")
            log.info("%s: %d%s %s (%.1f %s/s%s)", self.desc, self.n, of, self.unit, rate, self.unit, eta)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            log.info("%s: %d %s in %.1f s", self.desc, self.n - self.initial, self.unit, self.clock() - self.t0)

    def set_postfix(self, **_kw) -> None:  # tqdm's API; the log line has no room for it
        pass


def progress_bar(total: int | None, desc: str = "", unit: str = "it", initial: int = 0, **tqdm_kw):
    """A tqdm bar in a terminal, a :class:`LineProgress` otherwise (same ``update`` /
    ``set_postfix`` / ``close``). ``initial``: work already done of ``total`` (a resumed run).
    The one place d3nav makes a bar: every long loop's progress goes through here."""
    if is_terminal():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, initial=initial, **tqdm_kw)
    return LineProgress(total, desc, unit, initial=initial)


def track(iterable: Iterable, total: int | None = None, desc: str = "", unit: str = "it", **tqdm_kw) -> Iterator:
    """``iterable`` with progress (:func:`progress_bar`); ``total`` defaults to its length."""
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    bar = progress_bar(total, desc, unit, **tqdm_kw)
    try:
        for x in iterable:
            yield x
            bar.update(1)
    finally:
        bar.close()
