"""Plain data records that flow between capture/import, the log file, the simulator and the
estimators. Arrays carry their unit in the field name; frames are stated in docstrings.

Frames: body/sensor axes are FRD (x forward, y right, z down); the navigation frame is the
local-level NED frame (north, east, down); attitude is the body-to-NED rotation as a unit
quaternion ``[w, x, y, z]`` (scalar first) with ``v_ned = q * v_body * conj(q)``.

Time: float64 seconds on the log's time base (``LogMetadata.time_base``). An IMU sample at
``time_s[k]`` holds the increments over ``(time_s[k-1], time_s[k]]``; the first sample covers
the nominal sample period before ``time_s[0]``.

Public names: ImuSamples, ReferenceNav, GnssFixes, LogMetadata, CalibrationLog.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

BODY_FRAME = "FRD"
NAV_FRAME = "NED"


def _as_f8(a, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), "
                         f"got {arr.shape}")
    return arr


def _check_rows(obj, n: int, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is not None and value.shape[0] != n:
            raise ValueError(f"{type(obj).__name__}.{name}: {value.shape[0]} rows for "
                             f"{n} times")


@dataclass
class ImuSamples:
    """IMU output as increments in sensor axes (FRD), no coning/sculling compensation applied.

    time_s:        (N,) end time of each sample interval, s
    dtheta_rad:    (N, 3) angle increments, integral of angular rate over the interval, rad
    dvel_m_s:      (N, 3) velocity increments, integral of specific force over the interval, m/s
    temperature_c: optional (N,) sensor temperature, deg C
    counter:       optional (N,) device sample counter (uint32, wraps)
    """

    time_s: np.ndarray
    dtheta_rad: np.ndarray
    dvel_m_s: np.ndarray
    temperature_c: np.ndarray | None = None
    counter: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.time_s = np.ascontiguousarray(self.time_s, dtype=np.float64).reshape(-1)
        n = self.time_s.size
        self.dtheta_rad = _as_f8(self.dtheta_rad, (3,), "dtheta_rad")
        self.dvel_m_s = _as_f8(self.dvel_m_s, (3,), "dvel_m_s")
        for name in ("dtheta_rad", "dvel_m_s"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name}: {getattr(self, name).shape[0]} rows for {n} times")
        if self.temperature_c is not None:
            self.temperature_c = np.ascontiguousarray(self.temperature_c, dtype=np.float64)
        if self.counter is not None:
            self.counter = np.ascontiguousarray(self.counter, dtype=np.uint32)
        _check_rows(self, n, ("temperature_c", "counter"))

    def __len__(self) -> int:
        return self.time_s.size

    @classmethod
    def concat(cls, parts: list[ImuSamples | None]) -> ImuSamples | None:
        """Consecutive pieces joined (None for no samples; an optional field is kept only
        where every piece has it)."""
        return _concat(cls, parts)

    def slice(self, start: int, stop: int) -> ImuSamples:
        """Samples ``start:stop`` (views, not copies)."""
        return ImuSamples(
            self.time_s[start:stop], self.dtheta_rad[start:stop], self.dvel_m_s[start:stop],
            None if self.temperature_c is None else self.temperature_c[start:stop],
            None if self.counter is None else self.counter[start:stop])


@dataclass
class ReferenceNav:
    """Reference navigation solution (the better INS/GNSS), at its own output rate.

    time_s:        (N,) s
    lat_rad, lon_rad: (N,) geodetic WGS-84 latitude and longitude, rad
    height_m:      (N,) ellipsoidal height, m
    vel_ned_m_s:   (N, 3) velocity relative to Earth in NED, m/s
    quat_bn:       (N, 4) body(FRD)-to-NED attitude quaternion [w, x, y, z]
    pos_sigma_m:   optional (N, 3) 1-sigma position error north, east, down, m
    vel_sigma_m_s: optional (N, 3) 1-sigma velocity error north, east, down, m/s
    att_sigma_rad: optional (N, 3) 1-sigma roll, pitch, heading error, rad
    """

    time_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    height_m: np.ndarray
    vel_ned_m_s: np.ndarray
    quat_bn: np.ndarray
    pos_sigma_m: np.ndarray | None = None
    vel_sigma_m_s: np.ndarray | None = None
    att_sigma_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("time_s", "lat_rad", "lon_rad", "height_m"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name),
                                                     dtype=np.float64).reshape(-1))
        self.vel_ned_m_s = _as_f8(self.vel_ned_m_s, (3,), "vel_ned_m_s")
        self.quat_bn = _as_f8(self.quat_bn, (4,), "quat_bn")
        for name in ("pos_sigma_m", "vel_sigma_m_s", "att_sigma_rad"):
            if getattr(self, name) is not None:
                setattr(self, name, _as_f8(getattr(self, name), (3,), name))
        _check_rows(self, self.time_s.size, ("lat_rad", "lon_rad", "height_m", "vel_ned_m_s",
                                             "quat_bn", "pos_sigma_m", "vel_sigma_m_s",
                                             "att_sigma_rad"))

    def __len__(self) -> int:
        return self.time_s.size

    @classmethod
    def concat(cls, parts: list[ReferenceNav | None]) -> ReferenceNav | None:
        """Consecutive pieces joined (None for no samples)."""
        return _concat(cls, parts)


def _concat(cls, parts):
    parts = [p for p in parts if p is not None and len(p)]
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]

    def cat(name):
        vals = [getattr(p, name) for p in parts]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    return cls(**{name: cat(name) for name in parts[0].__dict__})


@dataclass
class GnssFixes:
    """GNSS receiver fixes (antenna position).

    time_s: (N,) s; lat_rad, lon_rad (N,) rad; height_m (N,) ellipsoidal, m
    pos_sigma_m:   optional (N, 3) 1-sigma north, east, down, m
    vel_ned_m_s:   optional (N, 3) NED velocity, m/s
    vel_sigma_m_s: optional (N, 3) 1-sigma NED velocity, m/s
    """

    time_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    height_m: np.ndarray
    pos_sigma_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    vel_sigma_m_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("time_s", "lat_rad", "lon_rad", "height_m"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name),
                                                     dtype=np.float64).reshape(-1))
        for name in ("pos_sigma_m", "vel_ned_m_s", "vel_sigma_m_s"):
            if getattr(self, name) is not None:
                setattr(self, name, _as_f8(getattr(self, name), (3,), name))
        _check_rows(self, self.time_s.size, ("lat_rad", "lon_rad", "height_m", "pos_sigma_m",
                                             "vel_ned_m_s", "vel_sigma_m_s"))

    def __len__(self) -> int:
        return self.time_s.size


@dataclass(eq=False)
class LogMetadata:
    """What the log says about the unit and the set-up.

    lever_arm_m: position of the MEMS sensor origin relative to the reference INS origin, in
        reference body axes (FRD), m. Without a reference INS: relative to the GNSS antenna,
        in vehicle axes (FRD).
    mounting_rpy_rad: roll, pitch, yaw (rad) of the MEMS sensor axes relative to the reference
        body axes (without a reference INS: the vehicle's) (a guess; the calibration refines
        residual misalignment).
    factory_coefficients: coefficients document (docs/coefficients.md) already applied to the
        MEMS data by the unit itself, or None if the data are raw.
    stationary_end_s: end of the initial stationary (alignment) part, s, if known.
    time_base: what the times count from: "gps" (GPS seconds), "host_monotonic", "unix"
        (seconds since 1970, as ROS stamps), "sim".
    mems_time_offset_s: estimated offset to add to the MEMS times to put them on the
        reference's clock (t_mems + offset = t_reference for the same motion), s; None if not
        estimated. The MEMS times in the file are not shifted by it (docs/capture.md).
    """

    unit_serial: str
    imu_model: str
    mems_rate_hz: float
    reference_rate_hz: float | None = None
    reference_imu_rate_hz: float | None = None
    gnss_rate_hz: float | None = None
    body_frame: str = BODY_FRAME
    nav_frame: str = NAV_FRAME
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mounting_rpy_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    factory_coefficients: dict[str, Any] | None = None
    stationary_end_s: float | None = None
    time_base: str = "sim"
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    mems_time_offset_s: float | None = None

    def __post_init__(self) -> None:
        self.lever_arm_m = np.asarray(self.lever_arm_m, dtype=np.float64).reshape(3)
        self.mounting_rpy_rad = np.asarray(self.mounting_rpy_rad, dtype=np.float64).reshape(3)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LogMetadata):
            return NotImplemented
        a, b = self.__dict__, other.__dict__
        return a.keys() == b.keys() and all(
            np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k]
            for k in a)


@dataclass
class CalibrationLog:
    """One drive: MEMS samples, the reference solution (None: calibrated against the GNSS
    fixes alone, memscal.gnss_reference), optional reference IMU and GNSS."""

    metadata: LogMetadata
    mems: ImuSamples
    reference: ReferenceNav | None
    reference_imu: ImuSamples | None = None
    gnss: GnssFixes | None = None

    def on_reference_clock(self, regularize: bool = True) -> CalibrationLog:
        """This log with its IMU times on the reference's clock (memscal.io.timing): the
        stamps regularized against the sample counter where they jitter, and
        ``metadata.mems_time_offset_s`` added to the MEMS times. The copy's metadata says
        offset 0 and ``extra["clock"]`` holds what was done, so a second call changes
        nothing; a log with nothing to do is returned itself."""
        from memscal.io.timing import on_clock

        if "clock" in self.metadata.extra:
            return self
        meta = self.metadata
        mems, rep = on_clock(self.mems, meta.mems_rate_hz, meta.mems_time_offset_s, regularize,
                             "MEMS")
        reports = {"mems": rep.to_json()}
        rimu = self.reference_imu
        if rimu is not None and len(rimu) > 1:
            rate = meta.reference_imu_rate_hz or 1.0 / float(np.median(np.diff(rimu.time_s)))
            rimu, rrep = on_clock(rimu, rate, 0.0, regularize, "reference IMU")
            reports["reference_imu"] = rrep.to_json()
        if mems is self.mems and rimu is self.reference_imu:
            return self
        extra = dict(meta.extra)
        extra["clock"] = reports
        return replace(self, metadata=replace(meta, mems_time_offset_s=0.0, extra=extra),
                       mems=mems, reference_imu=rimu)
