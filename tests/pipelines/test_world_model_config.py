"""``pipelines/configs/world-model.yaml``: the world-model dataset's plan (#22), checked
without building it: 10,000 frames at 10 Hz in whole drives, no drive shared with the
default build, enough train paths for K = 256 templates at 20 paths each."""

from __future__ import annotations

from pathlib import Path

import yaml

from models.trajectory_quantizer import MIN_PATHS_PER_TEMPLATE, k_for_paths
from pipelines.config import load_config
from pipelines.sources.spec import parse_spec
from pipelines.stages import default_pipeline

CONFIGS = Path(__file__).resolve().parents[2] / "pipelines" / "configs"


def _params(entry) -> dict[str, str]:
    return parse_spec(entry if isinstance(entry, str) else entry.spec).params_dict


def test_world_model_config_plans_10k_frames_in_whole_drives(tmp_path):
    cfg = load_config(CONFIGS / "world-model.yaml", [f"build.workdir={tmp_path}"],
                      default_pipeline().config_classes())
    specs = list(cfg.recordings)
    frames = sum(int(_params(s)["frames"]) for s in specs)
    assert frames >= 10_000 and cfg.stages["ingest"].fps == 10.0
    splits = cfg.splits
    ids = [r for part in (splits.train, splits.validation, splits.test) for r in part]
    assert len(ids) == len(set(ids)) == len(specs)  # every drive in exactly one split
    train_frames = frames * len(splits.train) // len(specs)
    # future + mirrored past path per frame, less the horizons at the ends of each drive
    paths = 2 * (train_frames - len(splits.train) * 2 * 40)
    assert k_for_paths(paths)[0] == 256 and paths >= MIN_PATHS_PER_TEMPLATE * 256
    default = yaml.safe_load((CONFIGS / "default.yaml").read_text())["recordings"]
    seeds = {_params(s)["seed"] for s in specs}
    assert len(seeds) == len(specs) and not seeds & {_params(s)["seed"] for s in default}


def test_held_out_drives_stop_for_visible_causes(tmp_path):
    """The test split holds stops for a pedestrian and for a vehicle, validation at least two
    stopping drives (the ego's plan is generated without rendering: half a second a drive)."""
    from pipelines.sources.synthetic.causes import CAUSES
    from pipelines.sources.synthetic.config import WorldConfig
    from pipelines.sources.synthetic.world import build_world

    cfg = load_config(CONFIGS / "world-model.yaml", [f"build.workdir={tmp_path}"],
                      default_pipeline().config_classes())
    by_id = {f"synth-s{int(_params(s)['seed']):04d}": _params(s) for s in cfg.recordings}

    def stops(rid: str) -> set[str]:
        w = build_world(WorldConfig.from_params(by_id[rid]))
        ids, _ = w.ego.causes_at(w.frame_times_ns)
        return {CAUSES[i] for i in ids} & {"stop_pedestrian", "stop_vehicle"}

    test = [stops(r) for r in cfg.splits.test]
    assert sum(bool(s) for s in test) >= 2 and set().union(*test) == {"stop_pedestrian", "stop_vehicle"}
    assert sum(bool(stops(r)) for r in cfg.splits.validation) >= 2

