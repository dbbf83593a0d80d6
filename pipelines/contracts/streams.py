"""Sensor streams a recording may carry, as arrays over int64 nanosecond timestamps.

- IMU in the vehicle body frame (x forward, y left, z up): gyro rad/s, accelerometer as
  specific force m/s^2 (about +9.81 on z at rest);
- GPS in WGS84 degrees, altitude and 1-sigma horizontal accuracy in metres;
- wheel speed in m/s."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GpsStream:
    """GPS fixes. ``t_ns`` (N,) int64; ``lat``/``lon`` (N,) float64 degrees;
    ``alt`` (N,) float64 metres (NaN if absent); ``accuracy`` (N,) float64 metres (NaN if absent)."""

    t_ns: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    accuracy: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class ImuStream:
    """IMU samples in the body frame. ``t_ns`` (N,) int64; ``gyro`` (N, 3) rad/s;
    ``accel`` (N, 3) m/s^2 specific force."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class SpeedStream:
    """Wheel speed. ``t_ns`` (N,) int64; ``speed`` (N,) float64 m/s."""

    t_ns: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])
