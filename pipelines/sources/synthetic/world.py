"""Assemble one world from a config: road, ego drive, static scene, traffic.

Each part draws from its own random stream seeded by ``(seed, part)``, so changing,
say, the number of pedestrians does not move the buildings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.sources.synthetic.agents import Traffic, build_traffic
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.ego import EgoTrack, simulate_ego
from pipelines.sources.synthetic.road import Road, build_road
from pipelines.sources.synthetic.scene import StaticWorld, build_static

_ROAD, _EGO, _STATIC, _TRAFFIC = 1, 2, 3, 4
SENSORS = 5  # stream tag used by :mod:`sensors`


def rng_for(cfg: WorldConfig, part: int) -> np.random.Generator:
    """The random stream of one part of the world."""
    return np.random.default_rng([cfg.seed, part])


@dataclass
class World:
    cfg: WorldConfig
    road: Road
    ego: EgoTrack
    static: StaticWorld
    traffic: Traffic

    @property
    def frame_times_ns(self) -> np.ndarray:
        return np.asarray(self.cfg.frame_times_ms(), dtype=np.int64) * 1_000_000


def build_world(cfg: WorldConfig) -> World:
    road = build_road(cfg, rng_for(cfg, _ROAD))
    ego = simulate_ego(cfg, road, rng_for(cfg, _EGO))
    static = build_static(cfg, road, rng_for(cfg, _STATIC))
    traffic = build_traffic(cfg, road, ego, rng_for(cfg, _TRAFFIC))
    return World(cfg, road, ego, static, traffic)
