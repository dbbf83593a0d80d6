"""The synthetic ego reacts to what its camera can see: every stop and swerve has an
agent in the world that explains it, present before the ego reacts, and the ground
truth says which cause held at each frame."""

from __future__ import annotations

import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipelines.sources.synthetic import WorldConfig, generate
from pipelines.sources.synthetic.causes import CAUSE_ID, CAUSES, STOP_GAP_M
from pipelines.sources.synthetic.ego import EGO_HALF_WIDTH, EGO_LENGTH_FRONT
from pipelines.sources.synthetic.world import build_world

SEEDS = range(1, 13)
STOPS = {CAUSE_ID["stop_pedestrian"], CAUSE_ID["stop_vehicle"]}
# behind a vehicle that has just moved off the ego still waits for room: "follow"
WAITS = STOPS | {CAUSE_ID["follow"]}


@pytest.fixture(scope="module")
def worlds():
    return {s: build_world(WorldConfig(seed=s, frames=200)) for s in SEEDS}


def _ego_sd(world):
    s, d, _ = world.road.project(world.ego.x, world.ego.y)
    return np.maximum.accumulate(s), d


def test_every_stop_has_a_visible_cause(worlds):
    """The ego only stands still behind a crossing pedestrian or a standing vehicle, and
    that agent exists in the traffic, ahead of the ego in its lane, while it waits."""
    n_stopped = 0
    for seed, w in worlds.items():
        ego = w.ego
        stopped = np.flatnonzero(ego.v[:-1] < 0.05)
        # standing still, not moving off (the cause ends the step the ego may go)
        stopped = stopped[np.isin(ego.cause[stopped], list(WAITS)) | (ego.a[stopped] <= 0)]
        if stopped.size == 0:
            continue
        n_stopped += 1
        assert set(ego.cause[stopped].tolist()) <= WAITS, f"seed {seed}: a stop with no cause"
        agents = {a.event: a for a in w.traffic.agents if a.event >= 0}
        s_e, d_e = _ego_sd(w)
        for k in stopped[::20]:
            a = agents[int(ego.cause_event[k])]
            s_a, d_a, _ = w.road.project(a.x[k:k + 1], a.y[k:k + 1])
            # its near side, from the ego's front bumper (a slow lead may be further)
            ahead = float(s_a[0] - a.template.size[0] / 2 - (s_e[k] + EGO_LENGTH_FRONT))
            limit = STOP_GAP_M + (1.5 if ego.cause[k] in STOPS else 6.0)
            assert 0.0 < ahead < limit, f"seed {seed}: the cause is {ahead:.1f} m ahead"
            if a.kind == "pedestrian":  # still in the ego's way
                assert abs(float(d_a[0] - d_e[k])) < EGO_HALF_WIDTH + 0.3 + 0.8 + 0.3
    assert n_stopped >= 6, f"only {n_stopped} of {len(SEEDS)} drives stop"


def test_causes_come_before_the_braking(worlds):
    """The pedestrian steps out (moves) before the ego brakes for them; the standing
    vehicle is there from the first frame. So a camera frame shows the cause first."""
    dt = worlds[1].ego.dt_ns * 1e-9
    for seed, w in worlds.items():
        ego = w.ego
        for a in w.traffic.agents:
            if a.event < 0 or a.parked:
                continue
            mine = np.flatnonzero(ego.cause_event == a.event)
            if mine.size == 0:
                continue
            first = int(mine[0])
            if a.kind == "pedestrian":
                moved = np.flatnonzero(np.hypot(np.diff(a.x), np.diff(a.y)) > 1e-4)
                assert moved.size and moved[0] <= first + int(0.2 / dt), f"seed {seed}"
            else:
                assert a.active[0], f"seed {seed}: the standing vehicle is not there at the start"


def test_swerves_pass_the_parked_vehicle_with_room(worlds):
    """Around a vehicle parked on its line the ego passes with at least 0.5 m of side
    clearance (body to body), and the parked vehicle does block the ego's original line."""
    n = 0
    for seed, w in worlds.items():
        s_e, d_e = _ego_sd(w)
        for a in w.traffic.agents:
            if a.event < 0 or not a.parked:
                continue
            n += 1
            s_a, d_a, _ = w.road.project(a.x[:1], a.y[:1])
            hl, hw = a.template.size[0] / 2, a.template.size[1] / 2
            beside = np.abs(s_e + (EGO_LENGTH_FRONT - 1.0) / 2 - s_a[0]) < 2.2 + hl
            assert beside.any(), f"seed {seed}: the ego never passes its parked vehicle"
            gap = np.abs(d_a[0] - d_e[beside]) - hw - EGO_HALF_WIDTH
            assert gap.min() > 0.5, f"seed {seed}: passes {gap.min():.2f} m from it"
            assert (ego_cause := set(w.ego.cause[w.ego.cause_event == a.event].tolist())) == {
                CAUSE_ID["swerve"]} or not ego_cause, seed
    assert n >= 4, f"only {n} swerves in {len(SEEDS)} drives"


def test_speed_changes_without_a_cause_are_rare(worlds):
    """The ego never brakes without a cause: in free driving it holds its speed or
    speeds back up; 'unexplained' changes cover under 15 % of all steps."""
    c = np.concatenate([w.ego.cause for w in worlds.values()])
    assert (c == CAUSE_ID["unexplained"]).mean() < 0.15
    a = np.concatenate([w.ego.a for w in worlds.values()])
    free = c == CAUSE_ID["free"]
    assert free.mean() > 0.1
    assert np.mean(a[free] > -0.3) > 0.99, "braking labelled as free driving"


def test_no_cause_means_no_unexplained_change():
    """With random_speed_changes=0 and no stops or swerves, nothing is 'unexplained'."""
    w = build_world(WorldConfig(seed=4, frames=200, stops=0, swerves=0, random_speed_changes=0))
    assert CAUSE_ID["unexplained"] not in set(w.ego.cause.tolist())
    assert not w.ego.causes


def test_ground_truth_files_record_the_cause(tmp_path):
    """gt/ego.parquet has one cause per frame; the agent behind a stop carries the same
    cause in gt/agents.parquet at those frames and is seen by the camera then."""
    root = generate(WorldConfig(seed=1, frames=150, width=256, height=128), tmp_path)
    ego = pq.read_table(root / "gt" / "ego.parquet").to_pandas()
    agents = pq.read_table(root / "gt" / "agents.parquet").to_pandas()
    assert len(ego) == 150 and set(ego.cause) <= set(CAUSES)
    stops = ego[ego.cause == "stop_pedestrian"]
    assert len(stops) > 10, ego.cause.value_counts()
    aid = int(stops.cause_agent_id.iloc[0])
    mine = agents[(agents.agent_id == aid) & agents.frame.isin(stops.frame)]
    assert (mine.cause == "stop_pedestrian").all()
    assert (mine.visible_px > 0).mean() > 0.9
    assert (agents[agents.agent_id != aid].cause == "").all()
    # reactive vehicles say why they drive as they do; every other agent leaves it empty
    from pipelines.sources.synthetic.reactions import REACTIONS

    moving = agents[agents.reaction != ""]
    assert len(moving) > 0 and set(moving.reaction) <= set(REACTIONS)
    assert (agents[agents.kind == "pedestrian"].reaction == "").all()
    assert (agents[agents.parked].reaction == "").all()
    assert math.isclose(float(ego.speed.min()), 0.0, abs_tol=1e-6)


def test_ingest_carries_the_cause_into_the_frame_index(tmp_path):
    """The ingest stage writes each dataset frame's cause (the source frame it took) into
    frames/index.parquet, where the shards stage reads it; other sources leave it null."""
    import json

    from pipelines.config import load_config
    from pipelines.engine import Pipeline
    from pipelines.runner import build
    from pipelines.sources.synthetic import SyntheticRecording
    from pipelines.stages.ingest import INDEX_FILE, Ingest

    p = Pipeline([Ingest()])
    cfg = load_config(None, [f"build.workdir={tmp_path / 'w'}", "build.workers=1",
                             'recordings=["synthetic:seed=1,frames=120,width=256,height=128"]',
                             'splits.train=["synth-s0001"]', "splits.required=[train]", "ingest.fps=5.0"],
                      p.config_classes())
    report = build(p, cfg)
    assert report.ok, [(o.task.label, o.error) for o in report.outcomes if o.status == "failed"]
    index = pq.read_table(report.output_dir("ingest", "synth-s0001") / "frames" / INDEX_FILE)
    src = next((tmp_path / "w").rglob("gt/world.json")).parent.parent
    truth = SyntheticRecording(src).ego_causes()
    got = index.column("cause").to_pylist()
    assert got == [truth[i] for i in index.column("source_index").to_pylist()] and len(got) == 60
    assert json.loads((src / "gt" / "world.json").read_text())["causes"]["frames"]["stop_pedestrian"] > 0
