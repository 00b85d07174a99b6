"""i2Nav text formats used by KF-GINS and OB_GINS (Wuhan University i2Nav group).

IMU file, text with one sample per line, or binary (``.bin``: the same values as
little-endian float64 records), 7 or 8 columns: GPS seconds of week; angle increments x, y,
z (rad); velocity increments x, y, z (m/s); optional odometer (ignored: the log has no
odometer channel). Axes are the IMU frame of KF-GINS: front, right,
down (FRD), so no conversion is needed.

Reference ``.nav`` file (KF-GINS truth / navresult), 11 columns: GPS week; GPS seconds of
week; latitude, longitude (deg); height (m, ellipsoidal); velocity north, east, down (m/s);
roll, pitch, yaw (deg).

GNSS position file, 7 columns: GPS seconds of week; latitude, longitude (deg); height (m);
1-sigma north, east, up (m).

Times are GPS seconds of week as in the files (metadata ``time_base`` "gps", the week in
``extra.gps_week``). Public names: read_imu, read_nav, read_gnss, export_i2nav
"""

from __future__ import annotations

import os

import numpy as np

from memscal.errors import MemscalError
from memscal.importers.text import read_table, write_table
from memscal.io.records import CalibrationLog, GnssFixes, ImuSamples, ReferenceNav
from memscal.nav.transform import euler_to_quat, quat_to_euler
from memscal.units import DEG


def read_imu(path: str | os.PathLike, columns: int | None = None) -> ImuSamples:
    """KF-GINS IMU file -> ImuSamples (FRD increments). A ``.bin`` file holds the same
    columns as little-endian float64 records (7 per sample, or ``columns``)."""
    if str(path).lower().endswith(".bin"):
        return _read_imu_bin(path, columns or 7)
    _, a = read_table(path, 7, 8, what="i2Nav IMU (7 or 8 columns)")
    return ImuSamples(a[:, 0], a[:, 1:4], a[:, 4:7])


def _read_imu_bin(path, columns: int) -> ImuSamples:
    try:
        raw = np.fromfile(path, dtype="<f8")
    except OSError as exc:
        raise MemscalError(f"{path}: cannot read i2Nav binary IMU: {exc.strerror}") from None
    if raw.size == 0 or raw.size % columns:
        raise MemscalError(f"{path}: {raw.size * 8} bytes is not a whole number of "
                           f"{columns}-double records (i2Nav binary IMU)")
    a = raw.reshape(-1, columns)
    return ImuSamples(a[:, 0], a[:, 1:4], a[:, 4:7])


def read_nav(path: str | os.PathLike) -> tuple[ReferenceNav, int]:
    """KF-GINS .nav file -> (ReferenceNav, GPS week of its first line)."""
    _, a = read_table(path, 11, 11, what="i2Nav .nav reference (11 columns)")
    weeks = np.unique(a[:, 0])
    if weeks.size > 1:
        raise MemscalError(f"{path}: the GPS week changes inside the file ({weeks[:3]}); "
                           "split the file at the week rollover")
    quat = euler_to_quat(a[:, 8] * DEG, a[:, 9] * DEG, a[:, 10] * DEG)
    return ReferenceNav(a[:, 1], a[:, 2] * DEG, a[:, 3] * DEG, a[:, 4], a[:, 5:8],
                        quat), int(weeks[0])


def read_gnss(path: str | os.PathLike) -> GnssFixes:
    """i2Nav GNSS position file (7 columns) -> GnssFixes (sigma up taken as sigma down)."""
    _, a = read_table(path, 7, 7, what="i2Nav GNSS (7 columns)")
    return GnssFixes(a[:, 0], a[:, 1] * DEG, a[:, 2] * DEG, a[:, 3], a[:, 4:7])


def export_i2nav(log: CalibrationLog, imu_path, nav_path, gnss_path=None,
                 gps_week: int = 0) -> None:
    """Write a log's MEMS, reference (and GNSS) in the i2Nav formats (17 digits)."""
    m = log.mems
    imu = [m.time_s, *m.dtheta_rad.T, *m.dvel_m_s.T]
    if str(imu_path).lower().endswith(".bin"):
        np.column_stack(imu).astype("<f8").tofile(imu_path)
    else:
        write_table(imu_path, imu)
    r = log.reference
    rpy = quat_to_euler(r.quat_bn) / DEG
    write_table(nav_path, [np.full(len(r), float(gps_week)), r.time_s, r.lat_rad / DEG,
                           r.lon_rad / DEG, r.height_m, *r.vel_ned_m_s.T, *rpy.T])
    if gnss_path is not None and log.gnss is not None:
        g = log.gnss
        sigma = g.pos_sigma_m if g.pos_sigma_m is not None else np.zeros((len(g), 3))
        write_table(gnss_path, [g.time_s, g.lat_rad / DEG, g.lon_rad / DEG, g.height_m,
                                *sigma.T])
