"""Sensor CSV reader shared by the ``video`` and ``bdd`` sources.

A phone logger writes one row per sample with a header line. The reader maps *logical*
stream names to the CSV's column names; the default mapping (:data:`DEFAULT_COLUMNS`)
expects these headers:

=================  ==========================================================
logical name       meaning (unit)
=================  ==========================================================
``timestamp``      sample time, milliseconds (``time_unit`` changes it) — required
``latitude``       WGS84 latitude, degrees
``longitude``      WGS84 longitude, degrees
``altitude``       metres above the ellipsoid (optional inside the GPS stream)
``gps_accuracy``   1-sigma horizontal accuracy, metres (optional)
``speed``          speed over ground, m/s
``gyro_x/y/z``     angular rate in the body frame (x fwd, y left, z up), rad/s
``accel_x/y/z``    specific force in the body frame, m/s^2 (about +9.81 on z at rest)
=================  ==========================================================

``columns`` maps logical names to the CSV's header names and overrides the defaults
one by one, e.g. ``{"timestamp": "Timestamp", "latitude": "Lat"}``.

Rules:

- the timestamp column must exist (:class:`CorruptFileError` naming file and column);
  every other column is optional: an absent column makes its stream absent (``None``);
- timestamps must not go backwards (:class:`TimestampError`); exact duplicates are
  dropped (the later row) with a warning and counted in the report;
- a row whose timestamp cell is empty or not a number is dropped and counted
  (``dropped_unreadable_rows``);
- GPS: rows whose latitude or longitude is empty, not a number, out of range, or
  exactly (0, 0) (what phones write without a fix) are left out of the GPS stream
  only; empty altitude / accuracy cells become NaN;
- IMU: present when the three gyro columns or the three accel columns exist; a
  missing triple is NaN; rows with an empty cell in a present IMU column are left
  out of the IMU stream; speed likewise.

Timestamps in the returned streams are on the CSV's own clock, converted to int64
nanoseconds; aligning them with the frames is the source's job.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines.contracts.errors import CorruptFileError, MissingFileError, SourceError
from pipelines.contracts.streams import GpsStream, ImuStream, SpeedStream
from pipelines.sources.base import ReadReport, SpecView, check_timestamps
from pipelines.sources.paths import resolve_inside

log = logging.getLogger(__name__)

DEFAULT_COLUMNS: dict[str, str] = {
    "timestamp": "timestamp",
    "latitude": "latitude",
    "longitude": "longitude",
    "altitude": "altitude",
    "gps_accuracy": "gps_accuracy",
    "speed": "speed",
    "gyro_x": "gyro_x",
    "gyro_y": "gyro_y",
    "gyro_z": "gyro_z",
    "accel_x": "accel_x",
    "accel_y": "accel_y",
    "accel_z": "accel_z",
}

# Nanoseconds per unit of the timestamp column.
TIME_UNITS: dict[str, int] = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}

_GYRO = ("gyro_x", "gyro_y", "gyro_z")
_ACCEL = ("accel_x", "accel_y", "accel_z")


def spec_columns(spec: SpecView) -> dict[str, str] | None:
    """A spec's ``col.<logical>=<header>`` parameters as a column mapping; None without any."""
    cols = {k[4:]: v for k, v in spec.params if k.startswith("col.")}
    return cols or None


@dataclass
class SensorTable:
    """What a sensor CSV holds. Streams are ``None`` when their columns are absent."""

    path: Path
    gps: GpsStream | None
    imu: ImuStream | None
    speed: SpeedStream | None
    rows: int  # data rows kept (after dropping duplicates and unreadable rows)
    t0_ns: int  # timestamp of the first kept row, ns (CSV clock)
    columns: dict[str, str]  # logical name -> CSV header actually found
    report: ReadReport = field(default_factory=ReadReport)

    def shifted(self, offset_ns: int) -> SensorTable:
        """A copy with every stream's timestamps moved by ``+offset_ns``."""

        def sh(t: np.ndarray) -> np.ndarray:
            return (t + np.int64(offset_ns)).astype(np.int64)

        return SensorTable(
            path=self.path,
            gps=None
            if self.gps is None
            else GpsStream(
                sh(self.gps.t_ns), self.gps.lat, self.gps.lon, self.gps.alt, self.gps.accuracy
            ),
            imu=None
            if self.imu is None
            else ImuStream(sh(self.imu.t_ns), self.imu.gyro, self.imu.accel),
            speed=None
            if self.speed is None
            else SpeedStream(sh(self.speed.t_ns), self.speed.speed),
            rows=self.rows,
            t0_ns=self.t0_ns + int(offset_ns),
            columns=dict(self.columns),
            report=self.report,
        )

    def require_overlap(self, frames_t_ns: np.ndarray, slack_s: float = 5.0) -> None:
        """Raise :class:`~pipelines.contracts.errors.TimestampError` naming the CSV when none of its streams
        overlaps the frames' time span (``frames_t_ns`` (N,) int64, the same clock), widened by
        ``slack_s`` seconds: a CSV in another clock or unit, not a sensor that started late."""
        from pipelines.contracts.errors import TimestampError

        spans = [(int(s.t_ns[0]), int(s.t_ns[-1])) for s in (self.gps, self.imu, self.speed)
                 if s is not None and len(s)]
        if not spans or not len(frames_t_ns):
            return
        f0, f1 = int(frames_t_ns[0]), int(frames_t_ns[-1])
        slack = int(slack_s * 1e9)
        if any(a <= f1 + slack and b >= f0 - slack for a, b in spans):
            return
        a, b = min(x for x, _ in spans), max(y for _, y in spans)
        raise TimestampError(self.path, f"sensor rows span {a / 1e9:.3f}..{b / 1e9:.3f} s but the frames "
                             f"{f0 / 1e9:.3f}..{f1 / 1e9:.3f} s: no overlap (expected the frames' clock and "
                             "unit; check the timestamp column's unit, or the recording's sensor offset)")

    @property
    def first_timestamp_ns(self) -> int | None:
        """Earliest timestamp of any stream (ns, CSV clock), None when all are absent."""
        firsts = [
            int(s.t_ns[0]) for s in (self.gps, self.imu, self.speed) if s is not None and len(s)
        ]
        return min(firsts) if firsts else None


def _float(cell: str) -> float:
    """Cell as float; NaN for empty or unparseable cells."""
    cell = cell.strip()
    if not cell:
        return math.nan
    try:
        return float(cell)
    except ValueError:
        return math.nan


def _timestamp_ns(cell: str, factor: int) -> int | None:
    cell = cell.strip()
    if not cell:
        return None
    try:
        return int(cell) * factor  # exact for integer epoch milliseconds
    except ValueError:
        pass
    try:
        x = float(cell)
    except ValueError:
        return None
    if not math.isfinite(x):
        return None
    return int(round(x * factor))


def _sniff_delimiter(header: str) -> str:
    for d in (",", ";", "\t"):
        if d in header:
            return d
    return ","


def read_sensor_csv(
    path: Path | str,
    columns: dict[str, str] | None = None,
    root: Path | str | None = None,
    *,
    time_unit: str = "ms",
) -> SensorTable:
    """Read a phone sensor CSV into GPS / IMU / speed streams.

    Args:
        path: the CSV (comma, semicolon or tab separated, one header line).
        columns: logical name -> CSV header, overriding :data:`DEFAULT_COLUMNS`.
        root: when given, ``path`` must resolve (symlinks followed) inside this
            folder, else :class:`SourceError`.
        time_unit: unit of the timestamp column: ``s``, ``ms`` (default), ``us``, ``ns``.

    Returns:
        a :class:`SensorTable` whose streams have int64 ns timestamps (CSV clock).
    """
    path = Path(path)
    if root is not None:
        resolve_inside(path, Path(root), what="sensor CSV")
    if not path.is_file():
        raise MissingFileError(path, "sensor CSV not found")
    if time_unit not in TIME_UNITS:
        raise SourceError(
            path, f"time_unit '{time_unit}' unknown; expected one of {sorted(TIME_UNITS)}"
        )
    mapping = dict(DEFAULT_COLUMNS)
    for k, v in (columns or {}).items():
        if k not in DEFAULT_COLUMNS:
            raise SourceError(
                path,
                f"unknown logical column '{k}' in the column mapping; known: {', '.join(DEFAULT_COLUMNS)}",
            )
        mapping[k] = str(v)

    report = ReadReport()
    try:
        with path.open("r", encoding="utf-8-sig", newline="") as f:
            header_line = f.readline()
            if not header_line.strip():
                raise CorruptFileError(
                    path,
                    "empty sensor CSV: expected a header line with a "
                    f"'{mapping['timestamp']}' column",
                )
            delim = _sniff_delimiter(header_line)
            header = [h.strip() for h in next(csv.reader([header_line], delimiter=delim))]
            index = {name: i for i, name in enumerate(header)}
            ts_col = mapping["timestamp"]
            if ts_col not in index:
                raise CorruptFileError(
                    path,
                    f"no timestamp column '{ts_col}' (columns found: {', '.join(header)}); "
                    "map yours in the recording spec, e.g. bdd:DIR?col.timestamp=YourName "
                    "(Python: columns={'timestamp': 'YourName'})",
                )
            found = {k: v for k, v in mapping.items() if v in index}
            wanted = [k for k in DEFAULT_COLUMNS if k in found and k != "timestamp"]
            t_list: list[int] = []
            vals: dict[str, list[float]] = {k: [] for k in wanted}
            unreadable = 0
            for lineno, row in enumerate(csv.reader(f, delimiter=delim), start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                t = (
                    _timestamp_ns(row[index[ts_col]], TIME_UNITS[time_unit])
                    if index[ts_col] < len(row)
                    else None
                )
                if t is None:
                    unreadable += 1
                    log.debug("%s: line %d: unreadable timestamp, row dropped", path, lineno)
                    continue
                t_list.append(t)
                for k in wanted:
                    j = index[found[k]]
                    vals[k].append(_float(row[j]) if j < len(row) else math.nan)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise CorruptFileError(path, f"cannot read the sensor CSV: {e}") from e

    if unreadable:
        log.warning("%s: dropped %d rows with an empty or non-numeric timestamp", path, unreadable)
        report.dropped_unreadable_rows += unreadable
    if not t_list:
        raise CorruptFileError(path, "no data row with a readable timestamp")
    t = np.asarray(t_list, dtype=np.int64)
    keep = check_timestamps(t, path, report, what="sensor CSV timestamps")
    t = t[keep]
    arr = {k: np.asarray(v, dtype=np.float64)[keep] for k, v in vals.items()}

    gps = _gps(path, t, arr)
    imu = _imu(path, t, arr, report)
    speed = None
    if "speed" in arr:
        ok = np.isfinite(arr["speed"])
        speed = SpeedStream(t_ns=t[ok], speed=arr["speed"][ok]) if ok.any() else None
    log.info(
        "%s: %d rows; gps %s, imu %s, speed %s",
        path,
        t.size,
        "absent" if gps is None else len(gps),
        "absent" if imu is None else len(imu),
        "absent" if speed is None else len(speed),
    )
    return SensorTable(
        path=path,
        gps=gps,
        imu=imu,
        speed=speed,
        rows=int(t.size),
        t0_ns=int(t[0]),
        columns=found,
        report=report,
    )


def _all_finite(arr: dict[str, np.ndarray], keys: Iterable[str], n: int) -> np.ndarray:
    ok = np.ones(n, dtype=bool)
    for k in keys:
        ok &= np.isfinite(arr[k])
    return ok


def _gps(path: Path, t: np.ndarray, arr: dict[str, np.ndarray]) -> GpsStream | None:
    if "latitude" not in arr or "longitude" not in arr:
        return None
    lat, lon = arr["latitude"], arr["longitude"]
    ok = _all_finite(arr, ("latitude", "longitude"), t.size)
    ok &= (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
    if not ok.any():
        log.warning("%s: GPS columns present but no row has a valid fix", path)
        return None
    nan = np.full(t.size, np.nan)
    return GpsStream(
        t_ns=t[ok],
        lat=lat[ok],
        lon=lon[ok],
        alt=arr.get("altitude", nan)[ok],
        accuracy=arr.get("gps_accuracy", nan)[ok],
    )


def _imu(
    path: Path, t: np.ndarray, arr: dict[str, np.ndarray], report: ReadReport
) -> ImuStream | None:
    has_g = all(k in arr for k in _GYRO)
    has_a = all(k in arr for k in _ACCEL)
    partial = [k for k in _GYRO + _ACCEL if k in arr]
    if not has_g and not has_a:
        if partial:
            report.notes.append(f"{path.name}: incomplete IMU columns {partial}; IMU stream absent")
            log.warning(
                "%s: incomplete IMU columns %s (need x, y and z); IMU stream absent", path, partial
            )
        return None
    present = (_GYRO if has_g else ()) + (_ACCEL if has_a else ())
    ok = _all_finite(arr, present, t.size)
    if not ok.any():
        return None
    n = int(ok.sum())
    gyro = np.stack([arr[k][ok] for k in _GYRO], axis=1) if has_g else np.full((n, 3), np.nan)
    accel = np.stack([arr[k][ok] for k in _ACCEL], axis=1) if has_a else np.full((n, 3), np.nan)
    if not (has_g and has_a):
        missing = "accelerometer" if has_g else "gyroscope"
        report.notes.append(f"{path.name}: no {missing} columns; those IMU values are NaN")
    return ImuStream(t_ns=t[ok], gyro=gyro, accel=accel)
