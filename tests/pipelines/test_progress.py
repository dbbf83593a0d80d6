"""Progress in a log stays readable: one line per ~10 s with count, rate and ETA, one at
the end, and no carriage-return redraws when stderr is not a terminal."""

from __future__ import annotations

import logging
import subprocess
import sys

from pipelines.progress import LineProgress, is_terminal, track
from tests.conftest import REPO


def test_line_progress_logs_at_its_interval_with_rate_and_eta(caplog):
    now = [0.0]
    bar = LineProgress(100, "vo[r1]", "frames", interval_s=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.INFO, logger="d3nav.progress"):
        for _ in range(100):
            now[0] += 0.5  # 2 frames/s
            bar.update(1)
        bar.close()
        bar.close()  # closing twice logs once
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 100 * 0.5 // 10 + 1  # every 10 s of 50, then the end
    assert lines[0] == "vo[r1]: 20/100 frames (2.0 frames/s, ETA 40 s)"
    assert lines[-1] == "vo[r1]: 100 frames in 50.0 s"


def test_track_is_the_iterable_and_logs_when_not_a_terminal(caplog):
    assert not is_terminal()  # pytest captures stderr
    with caplog.at_level(logging.INFO, logger="d3nav.progress"):
        assert list(track(range(5), desc="x", unit="rec")) == list(range(5))
    assert [r.getMessage() for r in caplog.records][-1].startswith("x: 5 rec in ")


def test_progress_written_to_a_file_has_no_redraws(tmp_path):
    log = tmp_path / "build.log"
    code = ("import logging; logging.basicConfig(level=logging.INFO)\n"
            "from pipelines.progress import track\n"
            "for _ in track(range(300), desc='ingest[r]', unit='frames'): pass\n")
    with log.open("w") as f:  # stderr is a file, as under nohup or 2> build.log
        r = subprocess.run([sys.executable, "-c", code], cwd=REPO, stderr=f, stdout=subprocess.DEVNULL, timeout=60)
    text = log.read_text()
    assert r.returncode == 0 and "\r" not in text and text.count("\n") <= 3 and "ingest[r]: 300 frames in" in text


def test_a_resumed_run_counts_its_rate_and_eta_from_where_it_resumed(caplog):
    now = [0.0]
    bar = LineProgress(1000, "train-segmenter", "step", interval_s=10.0, clock=lambda: now[0], initial=600)
    with caplog.at_level(logging.INFO, logger="d3nav.progress"):
        for _ in range(40):
            now[0] += 0.5  # 2 steps/s from step 600
            bar.update(1)
        bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "train-segmenter: 620/1000 step (2.0 step/s, ETA 190 s)"
    assert lines[-1] == "train-segmenter: 40 step in 20.0 s"


def test_every_long_loop_makes_its_bar_through_pipelines_progress():
    # A tqdm made elsewhere redraws into a log file (kilobytes of carriage returns per loop
    # under nohup or in CI); pipelines.progress is the one module that may create one.
    offenders = []
    for pkg in ("pipelines", "autolabel", "models"):
        for path in sorted((REPO / pkg).rglob("*.py")):
            if path.relative_to(REPO).as_posix() == "pipelines/progress.py":
                continue
            text = path.read_text()
            if "from tqdm" in text or "import tqdm" in text:
                offenders.append(path.relative_to(REPO).as_posix())
    assert offenders == []
