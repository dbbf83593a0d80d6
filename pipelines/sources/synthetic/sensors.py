"""GPS, IMU and wheel-speed streams sampled from the ego drive, clean and noisy.

- IMU (body frame x forward, y left, z up), one sample per integration tick
  ``t0 + k dt`` up to the last frame: gyro ``(0, 0, omega_k)`` rad/s; accelerometer =
  specific force ``(a_k, v_k omega_k, g)`` m/s^2 (flat road, no roll or pitch). Noisy
  = clean + a constant bias per axis (drawn once, N(0, *_bias_std)) + white noise
  N(0, *_noise_std).
- speed: ``v(t)`` at ``t0 + j / speed_rate_hz``; noisy = clean + N(0, speed_noise_std),
  clipped at 0 (a wheel sensor reports no negative speed).
- GPS: the camera's (the phone's) position at ``t0 + j / gps_rate_hz``; horizontal
  error per axis (east, north) with std ``gps_noise_m`` (AR(1) with time constant
  ``gps_noise_tau_s``, white when 0), vertical error 1.5x that; ``accuracy`` reports
  ``gps_noise_m``. Each fix is missing with probability ``gps_dropout_prob``.

With ``sensor_noise`` off the noisy columns equal the clean ones (dropouts remain).

Geodetic conversion: local tangent plane at the origin (x east, y north, z up) to
WGS84 with the meridian and prime-vertical radii at the origin latitude
(equirectangular; the error is below 1 cm within 2 km of the origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.ego import GRAVITY, EgoTrack

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def _radii(lat0_deg: float) -> tuple[float, float]:
    s = math.sin(math.radians(lat0_deg))
    w = 1.0 - WGS84_E2 * s * s
    return WGS84_A * (1 - WGS84_E2) / w ** 1.5, WGS84_A / math.sqrt(w)  # meridian, normal


def enu_to_geodetic(x: np.ndarray, y: np.ndarray, z: np.ndarray, lat0: float, lon0: float,
                    alt0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local east/north/up metres -> latitude, longitude (deg), altitude (m)."""
    rm, rn = _radii(lat0)
    lat = lat0 + np.degrees(np.asarray(y, np.float64) / rm)
    lon = lon0 + np.degrees(np.asarray(x, np.float64) / (rn * math.cos(math.radians(lat0))))
    return lat, lon, alt0 + np.asarray(z, np.float64)


def geodetic_to_enu(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, lat0: float, lon0: float,
                    alt0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`enu_to_geodetic`."""
    rm, rn = _radii(lat0)
    y = np.radians(np.asarray(lat, np.float64) - lat0) * rm
    x = np.radians(np.asarray(lon, np.float64) - lon0) * rn * math.cos(math.radians(lat0))
    return x, y, np.asarray(alt, np.float64) - alt0


@dataclass
class Streams:
    """All sensor streams of one recording (numpy arrays, float64 unless stated)."""

    imu_t_ns: np.ndarray  # (K,) int64
    gyro: np.ndarray  # (K, 3) noisy
    accel: np.ndarray
    gyro_clean: np.ndarray
    accel_clean: np.ndarray
    speed_t_ns: np.ndarray  # (S,) int64
    speed: np.ndarray
    speed_clean: np.ndarray
    gps_epoch_t_ns: np.ndarray  # (G,) int64, every epoch incl. dropped ones
    gps_valid: np.ndarray  # (G,) bool: fix present
    lat: np.ndarray  # (G,) noisy, NaN where dropped
    lon: np.ndarray
    alt: np.ndarray
    accuracy: np.ndarray
    lat_clean: np.ndarray
    lon_clean: np.ndarray
    alt_clean: np.ndarray
    gyro_bias: np.ndarray  # (3,)
    accel_bias: np.ndarray  # (3,)


def _grid(t0_ns: int, t_end_ns: int, rate_hz: float) -> np.ndarray:
    n = int(math.floor((t_end_ns - t0_ns) * 1e-9 * rate_hz + 1e-9)) + 1
    return t0_ns + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def sample_streams(cfg: WorldConfig, ego: EgoTrack, t_end_ns: int,
                   rng: np.random.Generator) -> Streams:
    """Sample every stream from the first frame to ``t_end_ns`` (the last frame)."""
    noisy = cfg.sensor_noise
    # IMU at the integration ticks
    k = np.arange((t_end_ns - ego.t0_ns) // ego.dt_ns + 1)
    kk = np.minimum(k, ego.n_steps - 1)
    imu_t = ego.t0_ns + k * ego.dt_ns
    gyro_c = np.zeros((k.size, 3))
    gyro_c[:, 2] = ego.omega[kk]
    accel_c = np.stack([ego.a[kk], ego.v[k] * ego.omega[kk], np.full(k.size, GRAVITY)], 1)
    gb = rng.normal(0.0, cfg.gyro_bias_std, 3) if noisy else np.zeros(3)
    ab = rng.normal(0.0, cfg.accel_bias_std, 3) if noisy else np.zeros(3)
    gn = rng.normal(0.0, 1.0, gyro_c.shape) * cfg.gyro_noise_std
    an = rng.normal(0.0, 1.0, accel_c.shape) * cfg.accel_noise_std
    gyro = gyro_c + gb + gn if noisy else gyro_c.copy()
    accel = accel_c + ab + an if noisy else accel_c.copy()

    # wheel speed
    sp_t = _grid(ego.t0_ns, t_end_ns, cfg.speed_rate_hz)
    sp_c = ego.state_at(sp_t)["v"]
    sn = rng.normal(0.0, 1.0, sp_c.shape) * cfg.speed_noise_std
    sp = np.maximum(sp_c + sn, 0.0) if noisy else sp_c.copy()

    # GPS of the camera position
    g_t = _grid(ego.t0_ns, t_end_ns, cfg.gps_rate_hz)
    st = ego.state_at(g_t)
    lat_c, lon_c, alt_c = enu_to_geodetic(st["x"], st["y"], np.full(g_t.size, ego.camera_height),
                                          cfg.origin_lat, cfg.origin_lon, cfg.origin_alt_m)
    w = rng.normal(0.0, 1.0, (g_t.size, 3))
    err = np.empty_like(w)
    phi = math.exp(-1.0 / (cfg.gps_rate_hz * cfg.gps_noise_tau_s)) if cfg.gps_noise_tau_s > 0 else 0.0
    err[0] = w[0]
    for j in range(1, g_t.size):
        err[j] = phi * err[j - 1] + math.sqrt(1 - phi * phi) * w[j]
    err *= np.array([cfg.gps_noise_m, cfg.gps_noise_m, 1.5 * cfg.gps_noise_m])
    valid = rng.uniform(size=g_t.size) >= cfg.gps_dropout_prob
    if noisy:
        lat, lon, alt = enu_to_geodetic(st["x"] + err[:, 0], st["y"] + err[:, 1],
                                        ego.camera_height + err[:, 2],
                                        cfg.origin_lat, cfg.origin_lon, cfg.origin_alt_m)
    else:
        lat, lon, alt = lat_c.copy(), lon_c.copy(), alt_c.copy()
    nan = np.where(valid, 1.0, np.nan)
    return Streams(
        imu_t_ns=imu_t, gyro=gyro, accel=accel, gyro_clean=gyro_c, accel_clean=accel_c,
        speed_t_ns=sp_t, speed=sp, speed_clean=sp_c,
        gps_epoch_t_ns=g_t, gps_valid=valid, lat=lat * nan, lon=lon * nan, alt=alt * nan,
        accuracy=np.full(g_t.size, cfg.gps_noise_m) * nan,
        lat_clean=lat_c, lon_clean=lon_c, alt_clean=alt_c, gyro_bias=gb, accel_bias=ab,
    )


def hold_index(t_samples: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each query time (-1 if none)."""
    return np.searchsorted(t_samples, t_query, side="right") - 1
