"""Parameters of the synthetic world: one frozen dataclass, validated from a spec.

Every number that changes the generated files is a field of :class:`WorldConfig`;
:func:`spec_identity` turns it (plus :data:`GENERATOR_VERSION`) into the canonical
dict that fingerprints a recording without rendering it.

Units: metres, seconds, radians unless the field name says otherwise (``_deg``,
``_hz``, ``_ms``). Intrinsics are in pixels of the ``width x height`` frames, pixel
centres at integer coordinates (OpenCV).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from pipelines.contracts.errors import SpecError

# Bump whenever the generated files change for the same parameters.
GENERATOR_VERSION = "1.3.0"  # 1.3.0: reactive traffic


@dataclass(frozen=True)
class WorldConfig:
    """All parameters of one synthetic recording (defaults: a 30 s Bengaluru drive)."""

    seed: int = 0
    frames: int = 300
    # --- camera ---------------------------------------------------------------
    width: int = 512
    height: int = 256
    fps: float = 10.0
    hfov_deg: float = 90.0  # used when fx == 0
    fx: float = 0.0  # pixels; 0 = from hfov_deg
    fy: float = 0.0  # pixels; 0 = fx (square pixels)
    cx: float = -1.0  # pixels; negative = image centre (width - 1) / 2
    cy: float = -1.0  # pixels; negative = image centre (height - 1) / 2
    camera_height_m: float = 1.5  # optical centre above the road
    camera_pitch_rad: float = 0.03  # positive = looking down
    stereo_baseline_m: float = 0.5  # virtual baseline behind Camera.bf and the disparity PNGs
    start_time_ms: int = 1_700_000_000_000  # timestamp of frame 0 (epoch milliseconds)
    # --- road and scenery -------------------------------------------------------
    road_width_m: float = 9.0  # mean kerb-to-kerb width; varies +-15 % along the road
    footpath_width_m: float = 2.5
    footpath_coverage: float = 0.85  # fraction of the road length with a raised footpath
    marking_coverage: float = 0.35  # fraction of the road length with (faded) markings
    pothole_density: float = 1.0  # relative amount of potholes and tar patches (0 = none)
    building_density: float = 0.85  # fraction of the frontage with buildings (rest: walls, gaps)
    tree_spacing_m: float = 18.0  # mean distance between trees along each side
    pole_spacing_m: float = 25.0  # mean distance between poles along each side
    sharp_turns: int = 2  # sharp (60-110 deg, radius 9-14 m) turns along the driven stretch
    # --- ego vehicle --------------------------------------------------------------
    cruise_speed_mps: float = 9.0  # typical target speed; the drive varies it in 0-15 m/s
    max_speed_mps: float = 15.0
    stops: int = 1  # stops for a visible cause (a pedestrian crossing, a vehicle standing ahead)
    swerves: int = 1  # vehicles parked on the ego's line that it pulls around
    random_speed_changes: float = 0.5  # per minute: speed changes with no visible cause
    wheelbase_m: float = 2.7
    max_steer_rad: float = 0.6
    # --- agents ---------------------------------------------------------------------
    n_vehicles: int = 14  # moving cars, auto-rickshaws, buses, trucks (both directions)
    n_two_wheelers: int = 12  # moving two-wheelers with riders
    n_pedestrians: int = 18  # walking along the footpath, standing, or crossing anywhere
    n_parked: int = 14  # parked cars, autos and two-wheelers at the kerb
    n_cut_ins: int = 2  # vehicles that overtake and cut in front of the ego vehicle
    # moving vehicles slow for bends, follow, and stop behind standing vehicles and for
    # pedestrians in their way (reactions.py); False: drawn around the rest, as before 1.3.0
    reactive_traffic: bool = True
    # --- sensors --------------------------------------------------------------------
    imu_rate_hz: float = 100.0  # also the rate the ego model is integrated at
    speed_rate_hz: float = 20.0
    gps_rate_hz: float = 1.0
    gps_noise_m: float = 2.0  # 1-sigma per horizontal axis (east, north); reported accuracy
    gps_noise_tau_s: float = 0.0  # correlation time of the GPS error (0 = white)
    gps_dropout_prob: float = 0.05  # probability that a fix is missing
    origin_lat: float = 12.9716  # WGS84 degrees of the world origin (x east, y north)
    origin_lon: float = 77.5946
    origin_alt_m: float = 920.0
    sensor_noise: bool = True  # False: GPS, IMU and speed streams are noise- and bias-free
    gyro_noise_std: float = 0.003  # rad/s per sample
    gyro_bias_std: float = 0.002  # rad/s, one constant bias per axis drawn per recording
    accel_noise_std: float = 0.05  # m/s^2 per sample
    accel_bias_std: float = 0.05  # m/s^2
    speed_noise_std: float = 0.05  # m/s per sample
    # --- image formation --------------------------------------------------------------
    image_noise: bool = True
    image_noise_std: float = 1.5  # 8-bit grey levels, Gaussian per pixel and channel
    exposure_change: bool = False  # slow gain drift plus occasional steps
    motion_blur: bool = False  # average of motion_blur_samples renders over the shutter
    motion_blur_samples: int = 3
    shutter_s: float = 0.02
    shadows: bool = True
    sun_azimuth_deg: float = 140.0  # from east, counter-clockwise
    sun_elevation_deg: float = 55.0
    haze_m: float = 350.0  # distance at which 63 % of the colour is haze

    # --- derived sizes ------------------------------------------------------------------
    @property
    def focal_x(self) -> float:
        """fx in pixels."""
        if self.fx > 0:
            return float(self.fx)
        return self.width / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def focal_y(self) -> float:
        return float(self.fy) if self.fy > 0 else self.focal_x

    @property
    def principal_x(self) -> float:
        return float(self.cx) if self.cx >= 0 else (self.width - 1) / 2.0

    @property
    def principal_y(self) -> float:
        return float(self.cy) if self.cy >= 0 else (self.height - 1) / 2.0

    @property
    def bf(self) -> float:
        """ORB-SLAM's ``Camera.bf``: virtual stereo baseline (m) times fx (px)."""
        return self.stereo_baseline_m * self.focal_x

    @property
    def imu_dt_ns(self) -> int:
        """IMU (and ego integration) period in whole nanoseconds."""
        return int(round(1e9 / self.imu_rate_hz))

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame."""
        return (self.frame_times_ms()[-1] - self.start_time_ms) / 1000.0

    def frame_times_ms(self) -> list[int]:
        """Frame timestamps, integer epoch milliseconds (frame j at round(j * 1000 / fps))."""
        return [self.start_time_ms + int(round(j * 1000.0 / self.fps)) for j in range(self.frames)]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_params(cls, params: dict[str, str | int | float | bool] | None) -> WorldConfig:
        """Build and validate a config from spec parameters (values may be strings).

        Raises :class:`SpecError` naming the key for an unknown key, a value of the wrong
        type (``frames=2.5``, ``seed=abc``) or out of range.
        """
        defaults = cls()
        names = [f.name for f in dataclasses.fields(cls)]
        kwargs: dict[str, Any] = {}
        for key, value in (params or {}).items():
            if key not in names:
                raise SpecError(
                    f"synthetic parameter '{key}' is unknown; known parameters: {', '.join(names)}"
                )
            kwargs[key] = _coerce(key, value, type(getattr(defaults, key)))
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Check ranges; raises :class:`SpecError` naming the offending key."""

        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise SpecError(f"synthetic parameter '{key}'={getattr(self, key)!r}: {what}")

        need(self.seed >= 0, "seed", "must be >= 0")
        need(2 <= self.frames <= 100_000, "frames", "must be in [2, 100000]")
        need(16 <= self.width <= 4096, "width", "must be in [16, 4096] pixels")
        need(16 <= self.height <= 4096, "height", "must be in [16, 4096] pixels")
        need(0.5 <= self.fps <= 120, "fps", "must be in [0.5, 120] Hz")
        need(10 <= self.hfov_deg <= 150, "hfov_deg", "must be in [10, 150] degrees")
        need(self.fx >= 0, "fx", "must be >= 0 (0 = from hfov_deg)")
        need(self.fy >= 0, "fy", "must be >= 0 (0 = fx)")
        need(0.3 <= self.camera_height_m <= 5, "camera_height_m", "must be in [0.3, 5] m")
        need(abs(self.camera_pitch_rad) <= 0.5, "camera_pitch_rad", "must be in [-0.5, 0.5] rad")
        need(self.stereo_baseline_m > 0, "stereo_baseline_m", "must be > 0")
        need(self.start_time_ms >= 0, "start_time_ms", "must be >= 0")
        need(5 <= self.road_width_m <= 30, "road_width_m", "must be in [5, 30] m")
        need(0.5 <= self.footpath_width_m <= 8, "footpath_width_m", "must be in [0.5, 8] m")
        for key in ("footpath_coverage", "marking_coverage", "building_density", "gps_dropout_prob"):
            need(0 <= getattr(self, key) <= 1, key, "must be in [0, 1]")
        need(self.gps_dropout_prob < 1, "gps_dropout_prob", "must be < 1")
        need(0 <= self.pothole_density <= 5, "pothole_density", "must be in [0, 5]")
        need(self.tree_spacing_m >= 3, "tree_spacing_m", "must be >= 3 m")
        need(self.pole_spacing_m >= 3, "pole_spacing_m", "must be >= 3 m")
        need(0 <= self.sharp_turns <= 20, "sharp_turns", "must be in [0, 20]")
        need(0 < self.max_speed_mps <= 15, "max_speed_mps", "must be in (0, 15] m/s")
        need(0 < self.cruise_speed_mps <= self.max_speed_mps, "cruise_speed_mps",
             "must be in (0, max_speed_mps]")
        need(0 <= self.stops <= 50, "stops", "must be in [0, 50]")
        need(0 <= self.swerves <= 50, "swerves", "must be in [0, 50]")
        need(0 <= self.random_speed_changes <= 10, "random_speed_changes", "must be in [0, 10] per minute")
        need(1 <= self.wheelbase_m <= 8, "wheelbase_m", "must be in [1, 8] m")
        need(0.2 <= self.max_steer_rad <= 0.8, "max_steer_rad", "must be in [0.2, 0.8] rad")
        for key in ("n_vehicles", "n_two_wheelers", "n_pedestrians", "n_parked", "n_cut_ins"):
            need(0 <= getattr(self, key) <= 500, key, "must be in [0, 500]")
        need(10 <= self.imu_rate_hz <= 1000, "imu_rate_hz", "must be in [10, 1000] Hz")
        need(abs(1e9 / self.imu_rate_hz - round(1e9 / self.imu_rate_hz)) < 1e-6, "imu_rate_hz",
             "its period must be a whole number of nanoseconds (e.g. 100, 200, 400 Hz)")
        need(0.2 <= self.speed_rate_hz <= 1000, "speed_rate_hz", "must be in [0.2, 1000] Hz")
        need(0.1 <= self.gps_rate_hz <= 20, "gps_rate_hz", "must be in [0.1, 20] Hz")
        need(0 <= self.gps_noise_m <= 50, "gps_noise_m", "must be in [0, 50] m")
        need(self.gps_noise_tau_s >= 0, "gps_noise_tau_s", "must be >= 0 s")
        need(-80 <= self.origin_lat <= 80, "origin_lat", "must be in [-80, 80] degrees")
        need(-180 <= self.origin_lon <= 180, "origin_lon", "must be in [-180, 180] degrees")
        for key in ("gyro_noise_std", "gyro_bias_std", "accel_noise_std", "accel_bias_std",
                    "speed_noise_std", "image_noise_std"):
            need(getattr(self, key) >= 0, key, "must be >= 0")
        need(2 <= self.motion_blur_samples <= 16, "motion_blur_samples", "must be in [2, 16]")
        need(0 < self.shutter_s <= 1.0 / self.fps, "shutter_s", "must be in (0, 1/fps] s")
        need(5 <= self.sun_elevation_deg <= 90, "sun_elevation_deg", "must be in [5, 90] degrees")
        need(self.haze_m > 0, "haze_m", "must be > 0 m")
        times = self.frame_times_ms()
        need(len(set(times)) == len(times), "fps", "frames must be at least 1 ms apart")


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _coerce(key: str, value: Any, kind: type) -> Any:
    """Convert a spec value (possibly a string) to the field's type, or raise SpecError."""

    def bad(expected: str) -> SpecError:
        return SpecError(f"synthetic parameter '{key}'={value!r}: expected {expected}")

    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise bad("a boolean (true/false)")
    if isinstance(value, bool):
        raise bad("an integer" if kind is int else "a number")
    if kind is int:
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        raise bad("an integer")
    if kind is float:
        if isinstance(value, (int, float)):
            x = float(value)
        elif isinstance(value, str):
            try:
                x = float(value.strip())
            except ValueError:
                raise bad("a number") from None
        else:
            raise bad("a number")
        if not math.isfinite(x):
            raise bad("a finite number")
        return x
    raise bad(kind.__name__)  # pragma: no cover - every field is bool, int or float


def default_id(cfg: WorldConfig) -> str:
    """The recording id used when none is given: ``synth-s{seed:04d}``."""
    return f"synth-s{cfg.seed:04d}"


def check_rec_id(rec_id: str) -> str:
    """Return ``rec_id`` if it is a plain folder name, else raise :class:`SpecError`."""
    if (not rec_id or rec_id in (".", "..") or rec_id.startswith(".")
            or any(c in rec_id for c in "/\\\0")):
        raise SpecError(f"recording id {rec_id!r} must be a plain folder name (no '/', not starting "
                        "with '.')")
    return rec_id


def spec_identity(cfg: WorldConfig) -> dict[str, Any]:
    """Canonical JSON-able identity of a synthetic recording: every parameter plus the
    generator version (same identity -> byte-identical files)."""
    return {
        "generator": "d3nav.synthetic",
        "generator_version": GENERATOR_VERSION,
        "params": {k: v for k, v in sorted(cfg.to_dict().items())},
    }
