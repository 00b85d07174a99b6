"""Generic CSV (or whitespace-separated) tables with a header row and a column mapping.

MEMS table fields: ``time``, ``gx gy gz`` (angular rate or angle increment), ``ax ay az``
(specific force or velocity increment), optional ``temperature`` (deg C) and ``counter``.
Reference table fields: ``time``, ``lat lon`` (geodetic), ``height`` (ellipsoidal, m),
``vn ve vd`` (NED velocity, m/s), ``roll pitch yaw`` (body-to-NED Z-Y-X Euler angles).
A mapping ``field=column`` (comma separated, e.g. ``time=t,gx=wx,gy=wy,...``) names the
file's columns; fields not mapped are looked up by their own name.

Units are options (CsvUnits): time in s, ms, us or ns; rates in rad/s or deg/s, or
increments in rad or deg; specific force in m/s^2 or g, or increments in m/s; angles and
latitude/longitude in rad or deg. ``mems_axes`` maps the file's sensor axes to FRD (e.g.
``x,-y,-z`` for FLU data). Rates are stored as increments ``rate * dt`` with ``dt`` the time
since the previous sample (the first sample uses the median period).

Public names: CsvUnits, read_mems_csv, read_reference_csv, export_csv, parse_mapping,
MEMS_FIELDS, REFERENCE_FIELDS
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.errors import MemscalError
from memscal.importers.text import read_table, write_table
from memscal.io.records import CalibrationLog, ImuSamples, ReferenceNav
from memscal.nav.transform import euler_to_quat, quat_to_euler
from memscal.protocols.base import parse_axes
from memscal.units import DEG, G0

MEMS_FIELDS = ("time", "gx", "gy", "gz", "ax", "ay", "az")
MEMS_OPTIONAL = ("temperature", "counter")
REFERENCE_FIELDS = ("time", "lat", "lon", "height", "vn", "ve", "vd", "roll", "pitch", "yaw")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
GYRO_UNITS = {"rad/s": (1.0, True), "deg/s": (DEG, True), "rad": (1.0, False),
              "deg": (DEG, False)}
ACCEL_UNITS = {"m/s2": (1.0, True), "g": (G0, True), "m/s": (1.0, False)}
ANGLE_UNITS = {"rad": 1.0, "deg": DEG}


@dataclass
class CsvUnits:
    time: str = "s"
    gyro: str = "rad/s"
    accel: str = "m/s2"
    angle: str = "deg"
    mems_axes: str = "x,y,z"

    def __post_init__(self) -> None:
        for name, table in (("time", TIME_UNITS), ("gyro", GYRO_UNITS), ("accel", ACCEL_UNITS),
                            ("angle", ANGLE_UNITS)):
            if getattr(self, name) not in table:
                raise MemscalError(f"{name} unit {getattr(self, name)!r} is not one of "
                                   f"{', '.join(table)}")
        if GYRO_UNITS[self.gyro][1] != ACCEL_UNITS[self.accel][1]:
            raise MemscalError(f"gyro unit {self.gyro} and accel unit {self.accel}: both must "
                               "be rates (rad/s or deg/s with m/s2 or g) or both increments "
                               "(rad or deg with m/s)")


def parse_mapping(text: str | None) -> dict[str, str]:
    """``"time=t,gx=wx"`` -> {"time": "t", "gx": "wx"}."""
    out: dict[str, str] = {}
    for part in (text or "").split(","):
        if not part.strip():
            continue
        key, sep, col = part.partition("=")
        if not sep or not key.strip() or not col.strip():
            raise MemscalError(f"column mapping {part!r}: expected FIELD=COLUMN")
        out[key.strip()] = col.strip()
    return out


def _columns(path, names: list[str], mapping: dict[str, str], fields, optional=()):
    unknown = set(mapping) - set(fields) - set(optional)
    if unknown:
        raise MemscalError(f"column mapping names unknown fields {sorted(unknown)}; the "
                           f"fields are {', '.join((*fields, *optional))}")
    index = {}
    for f in (*fields, *optional):
        col = mapping.get(f, f)
        if col in names:
            index[f] = names.index(col)
        elif f in fields:
            raise MemscalError(f"{path}: no column {col!r} for field {f!r} (columns: "
                               f"{', '.join(names)})")
    return index


def read_mems_csv(path, mapping: dict[str, str] | None = None,
                  units: CsvUnits | None = None) -> ImuSamples:
    """A MEMS table -> ImuSamples (FRD increments)."""
    units = units or CsvUnits()
    names, a = read_table(path, 7, header=True, what="MEMS CSV")
    idx = _columns(path, names, mapping or {}, MEMS_FIELDS, MEMS_OPTIONAL)
    t = a[:, idx["time"]] * TIME_UNITS[units.time]
    axes = parse_axes(units.mems_axes)
    gscale, is_rate = GYRO_UNITS[units.gyro]
    ascale, _ = ACCEL_UNITS[units.accel]
    gyro = a[:, [idx["gx"], idx["gy"], idx["gz"]]] @ axes.T * gscale
    accel = a[:, [idx["ax"], idx["ay"], idx["az"]]] @ axes.T * ascale
    if is_rate:
        dt = np.diff(t)
        if t.size < 2 or np.any(dt <= 0):
            bad = int(np.argmax(dt <= 0)) + 1 if t.size >= 2 else 0
            raise MemscalError(f"{path}: time does not increase at data row {bad + 1} "
                               f"(t={t[bad]:.6f} s); rates need increasing times")
        dt = np.concatenate([[np.median(dt)], dt])
        gyro, accel = gyro * dt[:, None], accel * dt[:, None]
    temp = a[:, idx["temperature"]] if "temperature" in idx else None
    counter = a[:, idx["counter"]].astype(np.int64) % 2**32 if "counter" in idx else None
    return ImuSamples(t, gyro, accel, temp, counter)


def read_reference_csv(path, mapping: dict[str, str] | None = None,
                       units: CsvUnits | None = None) -> ReferenceNav:
    """A reference table -> ReferenceNav."""
    units = units or CsvUnits()
    names, a = read_table(path, 10, header=True, what="reference CSV")
    idx = _columns(path, names, mapping or {}, REFERENCE_FIELDS)
    ang = ANGLE_UNITS[units.angle]
    col = {f: a[:, i] for f, i in idx.items()}
    return ReferenceNav(col["time"] * TIME_UNITS[units.time], col["lat"] * ang,
                        col["lon"] * ang, col["height"],
                        np.column_stack([col["vn"], col["ve"], col["vd"]]),
                        euler_to_quat(col["roll"] * ang, col["pitch"] * ang, col["yaw"] * ang))


def export_csv(log: CalibrationLog, mems_path, reference_path) -> None:
    """MEMS increments (rad, m/s) and reference (deg) as CSV with the default field names."""
    m = log.mems
    write_table(mems_path, [m.time_s, *m.dtheta_rad.T, *m.dvel_m_s.T],
                header=",".join(MEMS_FIELDS), sep=",")
    r = log.reference
    rpy = quat_to_euler(r.quat_bn) / DEG
    write_table(reference_path, [r.time_s, r.lat_rad / DEG, r.lon_rad / DEG, r.height_m,
                                 *r.vel_ned_m_s.T, *rpy.T],
                header=",".join(REFERENCE_FIELDS), sep=",")
