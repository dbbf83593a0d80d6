"""The Ray executor: same bytes as the local executor, survives a killed worker."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from pipelines.runner import build
from tests.engine.test_engine import statuses, tree_digest
from tests.engine.toy import toy_config, toy_pipeline

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'd3nav[ray]')")


@pytest.fixture(scope="module")
def ray_cluster():
    os.environ["TOY_SLEEP_S"] = "0.5"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1",
             runtime_env={"env_vars": {"TOY_SLEEP_S": "0.5",
                                       "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.dirname(__file__)))}})
    yield
    ray.shutdown()
    os.environ.pop("TOY_SLEEP_S", None)


def test_ray_matches_local_bytes(tmp_path, ray_cluster):
    local = build(toy_pipeline(), toy_config(tmp_path / "local", ["build.workers=2"]))
    remote = build(toy_pipeline(), toy_config(tmp_path / "ray", ["build.workers=2", "build.executor=ray"]))
    assert local.ok and remote.ok
    assert tree_digest(tmp_path / "local" / "cache") == tree_digest(tmp_path / "ray" / "cache")


def test_ray_worker_killed_mid_task_is_retried(tmp_path, ray_cluster):
    markers = tmp_path / "m"
    killed = []

    def killer():
        deadline = time.time() + 60
        target = markers / "started-synth-s0002"
        while time.time() < deadline and not target.exists():
            time.sleep(0.02)
        if target.exists():
            time.sleep(0.1)  # inside the task's sleep, after part1.npy was written
            pid = int(target.read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    th = threading.Thread(target=killer)
    th.start()
    cfg = toy_config(tmp_path / "ray", ["build.workers=2", "build.executor=ray", f"gen.marker_dir={markers}"])
    report = build(toy_pipeline(), cfg)
    th.join()
    assert killed, "the worker was not killed"
    assert report.ok, report.failed_recordings
    ref = build(toy_pipeline(), toy_config(tmp_path / "local", ["build.workers=1", f"gen.marker_dir={markers}"]))
    assert set(statuses(ref).values()) == {"ran"}
    assert tree_digest(tmp_path / "ray" / "cache") == tree_digest(tmp_path / "local" / "cache")
