"""Latitude / longitude to local east-north metres and back (GPS fixes in the pose graph)."""

from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius; a sphere is enough within a drive


def latlon_to_enu(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Equirectangular ENU (east, north) metres around (lat0, lon0); accurate to < 0.1 % within 10 km."""
    e = np.radians(np.asarray(lon) - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    n = np.radians(np.asarray(lat) - lat0) * EARTH_RADIUS_M
    return np.stack([e, n], -1)


def enu_to_latlon(en: np.ndarray, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """East/north offsets ``en`` (..., 2) in metres from (``lat0``, ``lon0``) degrees → latitude,
    longitude (...,) in degrees (local tangent plane, spherical Earth)."""
    lat = lat0 + np.degrees(en[..., 1] / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(en[..., 0] / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return lat, lon
