"""Generic CSV (or whitespace-separated) tables with a header row and a column mapping.

MEMS table fields: ``time``, ``gx gy gz`` (angular rate or angle increment), ``ax ay az``
(specific force or velocity increment), optional ``temperature`` (deg C) and ``counter``.
Reference table fields: ``time``, ``lat lon`` (geodetic), ``height`` (ellipsoidal, m),
``vn ve vd`` (NED velocity, m/s), ``roll pitch yaw`` (body-to-NED Z-Y-X Euler angles).
A mapping ``field=column`` (comma separated, e.g. ``time=t,gx=wx,gy=wy,...``) names the
file's columns; fields not mapped are looked up by their own name.

GNSS fixes ride in the MEMS table, on the rows of the samples at their times (GNSS_SETS):
``gnss_lat gnss_lon`` (geodetic, the angle unit), ``gnss_height`` (ellipsoidal, m), optional
``gnss_sd_n gnss_sd_e gnss_sd_u`` (1-sigma north, east, up, m; up is stored as down),
optional ``gnss_vn gnss_ve gnss_vd`` (NED velocity, m/s) with optional ``gnss_sd_vn
gnss_sd_ve gnss_sd_vd`` (1-sigma, m/s). A set's fields go together; a row with
``gnss_lat`` empty is not a fix and has no GNSS values; a fix has all its set's values but
the velocity, which may be empty (NaN in the log; its sigmas are then dropped). Empty fields
are allowed only there: the MEMS fields need a value on every row.

Units are options (CsvUnits): time in s, ms, us or ns; rates in rad/s or deg/s, or
increments in rad or deg; specific force in m/s^2 or g, or increments in m/s; angles and
latitude/longitude in rad or deg. ``mems_axes`` maps the file's sensor axes to FRD (e.g.
``x,-y,-z`` for FLU data). Rates are stored as increments ``rate * dt`` with ``dt`` the time
since the previous sample (the first sample uses the median period).

Public names: CsvUnits, read_mems_csv, read_mems_gnss_csv, read_reference_csv, export_csv,
parse_mapping, MEMS_FIELDS, REFERENCE_FIELDS, GNSS_SETS, GNSS_FIELDS
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.errors import MemscalError
from memscal.importers.text import column_name, read_table, read_table_rows, write_table
from memscal.io.records import CalibrationLog, GnssFixes, ImuSamples, ReferenceNav
from memscal.nav.transform import euler_to_quat, quat_to_euler
from memscal.protocols.base import parse_axes
from memscal.units import DEG, G0

MEMS_FIELDS = ("time", "gx", "gy", "gz", "ax", "ay", "az")
MEMS_OPTIONAL = ("temperature", "counter")
REFERENCE_FIELDS = ("time", "lat", "lon", "height", "vn", "ve", "vd", "roll", "pitch", "yaw")
#: GNSS fields in the MEMS table: position, its sigmas, velocity, its sigmas
GNSS_SETS = (("gnss_lat", "gnss_lon", "gnss_height"), ("gnss_sd_n", "gnss_sd_e", "gnss_sd_u"),
             ("gnss_vn", "gnss_ve", "gnss_vd"), ("gnss_sd_vn", "gnss_sd_ve", "gnss_sd_vd"))
GNSS_FIELDS = tuple(f for fields in GNSS_SETS for f in fields)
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


def _read_csv(path, min_cols: int, what: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(column names, float64 (N, C) with NaN for empty fields, file line of each row)."""
    return read_table_rows(path, min_cols, header=True, what=what, empty_as_nan=True)


def _cell_error(path, names, lines, k: int, j: int, text: str) -> MemscalError:
    return MemscalError(f"{path}, line {lines[k]}, column {column_name(names, j)}: {text}")


def _gnss(path, names, a, lines, idx, mapping, t, units: CsvUnits) -> GnssFixes | None:
    """The GNSS fixes of a MEMS table (see the module docstring), or None without them."""
    for f in GNSS_FIELDS:
        if f in mapping and f not in idx:
            raise MemscalError(f"{path}: no column {mapping[f]!r} for field {f!r} (columns: "
                               f"{', '.join(names)})")
    have = [all(f in idx for f in fields) for fields in GNSS_SETS]
    for fields in GNSS_SETS:
        if any(f in idx for f in fields) and not all(f in idx for f in fields):
            miss = next(f for f in fields if f not in idx)
            raise MemscalError(f"{path}: no column {mapping.get(miss, miss)!r} for field "
                               f"{miss!r}: the fields {', '.join(fields)} go together "
                               f"(columns: {', '.join(names)})")
    if not have[0]:
        if any(have):
            raise MemscalError(f"{path}: GNSS columns without the position fields "
                               f"{', '.join(GNSS_SETS[0])}")
        return None
    if have[3] and not have[2]:
        raise MemscalError(f"{path}: GNSS velocity sigmas without the velocity fields "
                           f"{', '.join(GNSS_SETS[2])}")
    cols = {i: [idx[f] for f in fields] for i, fields in enumerate(GNSS_SETS) if have[i]}
    vals = {i: a[:, c] for i, c in cols.items()}
    given = {i: ~np.isnan(v) for i, v in vals.items()}       # (N, 3) bool per set
    fix = given[0][:, 0]
    with_vel = given[2].all(axis=1) if 2 in given else np.zeros_like(fix)
    for i, g in given.items():
        some, every = g.any(axis=1), g.all(axis=1)
        # (rows in error, name the first given (True) or first empty (False) cell, message)
        checks = [(some & ~every, False, "empty where the other fields of its set have "
                   "values"),
                  (some & ~fix, True, "a GNSS value on a row without a fix (gnss_lat empty)")]
        if i == 1:
            checks.append((fix & ~every, False, "empty on a GNSS fix"))
        if i == 3:
            checks += [(with_vel & ~every, False, "empty on a GNSS fix with a velocity"),
                       (some & ~with_vel, True, "a velocity sigma without a velocity")]
        for bad, name_given, text in checks:
            if bad.any():
                k = int(np.argmax(bad))
                j = cols[i][int(np.argmax(g[k] == name_given))]
                raise _cell_error(path, names, lines, k, j, text)
    if not fix.any():
        return None
    ang = ANGLE_UNITS[units.angle]
    p = vals[0][fix]
    sd = vals[1][fix] if 1 in vals else None             # the up sigma stands for down
    vel = vals[2][fix] if with_vel[fix].any() else None  # NaN on fixes without one
    vsd = vals[3][fix] if 3 in vals and with_vel[fix].all() else None
    return GnssFixes(t[fix], p[:, 0] * ang, p[:, 1] * ang, p[:, 2], sd, vel, vsd)


def read_mems_csv(path, mapping: dict[str, str] | None = None,
                  units: CsvUnits | None = None) -> ImuSamples:
    """A MEMS table -> ImuSamples (FRD increments)."""
    return read_mems_gnss_csv(path, mapping, units)[0]


def read_mems_gnss_csv(path, mapping: dict[str, str] | None = None,
                       units: CsvUnits | None = None) -> tuple[ImuSamples, GnssFixes | None]:
    """A MEMS table -> (ImuSamples (FRD increments), its GNSS fixes or None)."""
    units = units or CsvUnits()
    mapping = mapping or {}
    names, a, lines = _read_csv(path, 7, "MEMS CSV")
    idx = _columns(path, names, mapping, MEMS_FIELDS, MEMS_OPTIONAL + GNSS_FIELDS)
    for f in (*MEMS_FIELDS, *MEMS_OPTIONAL):
        empty = np.isnan(a[:, idx[f]]) if f in idx else None
        if empty is not None and empty.any():
            k = int(np.argmax(empty))
            raise _cell_error(path, names, lines, k, idx[f], f"no value (MEMS field {f!r} "
                              "needs one on every row)")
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
    return (ImuSamples(t, gyro, accel, temp, counter),
            _gnss(path, names, a, lines, idx, mapping, t, units))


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
