"""Import ROS 2 MCAP bags (no ROS installation needed: ``mcap`` + ``mcap-ros2-support``), and
export a calibration log as one, for round trips.

Topics are chosen by the caller: the MEMS IMU (sensor_msgs/msg/Imu), optionally the
reference IMU (Imu), the reference position (sensor_msgs/msg/NavSatFix: latitude and
longitude in deg, altitude above the WGS-84 ellipsoid), the reference attitude
(nav_msgs/msg/Odometry or Imu: orientation body-to-ENU), GNSS fixes (NavSatFix) and their
velocity (geometry_msgs/msg/TwistStamped or TwistWithCovarianceStamped: ENU; or Odometry:
twist in its child frame, see ros2_msgs.twist_to_ned), matched to each fix as the nearest
stamp within half the median fix interval (none: NaN; none at all: no velocity). The
reference solution is formed at the attitude messages' times: position interpolated linearly
from the fixes (samples outside the fixes' time span are dropped), velocity from the
Odometry twist (child frame, rotated to NED) or, for an Imu attitude source, from the
differenced fix positions. Frames are converted explicitly (memscal.importers.ros2_msgs):
FLU -> FRD, ENU -> NED. IMU rates are stored as increments ``rate * dt`` (dt from the
integer-ns stamps, exact; the first sample uses the nominal period). Times: ``header.stamp``
(default) or the MCAP log time, in s (float64: Unix times are resolved to 0.24 us).

A bag cut off while recording (no summary) is read up to the cut. Decoding costs about 28 us
per Imu message, more for Odometry (a 1-hour bag with 200 Hz MEMS and a 100 Hz reference,
1.85 M messages: about 1 minute); ``progress`` is called with the fraction of the selected
topics' messages read.

Public names: Ros2Topics, import_ros2, export_ros2, list_topics, IMU_TYPE, FIX_TYPE,
ODOM_TYPE, TWIST_TYPE, TWIST_COV_TYPE
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from memscal.errors import MemscalError
from memscal.importers.ros2_msgs import (
    IMU_MSGDEF,
    NAVSATFIX_MSGDEF,
    ODOMETRY_MSGDEF,
    TWISTCOVSTAMPED_MSGDEF,
    TWISTSTAMPED_MSGDEF,
    enu_to_ned,
    flu_to_frd,
    quat_bn_from_ros,
    quat_ros_from_bn,
    twist_to_ned,
)
from memscal.io.records import CalibrationLog, GnssFixes, ImuSamples, ReferenceNav
from memscal.nav import earth
from memscal.nav.transform import quat_rotate
from memscal.units import DEG

IMU_TYPE = "sensor_msgs/msg/Imu"
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TWIST_TYPE = "geometry_msgs/msg/TwistStamped"
TWIST_COV_TYPE = "geometry_msgs/msg/TwistWithCovarianceStamped"


@dataclass
class Ros2Topics:
    """Which topics hold what. ``mems_frame``: the MEMS Imu's body axes, "flu" (REP 103) or
    "frd"; ``time_source``: "header" (header.stamp) or "log" (MCAP log time);
    ``gnss_velocity``: the GNSS fixes' velocity (TwistStamped, TwistWithCovarianceStamped or
    Odometry)."""

    mems: str
    reference_fix: str | None = None
    reference_attitude: str | None = None
    reference_imu: str | None = None
    gnss: str | None = None
    mems_frame: str = "flu"
    time_source: str = "header"
    gnss_velocity: str | None = None

    def selected(self) -> dict[str, str]:
        return {k: v for k, v in (("mems", self.mems), ("reference_fix", self.reference_fix),
                                  ("reference_attitude", self.reference_attitude),
                                  ("reference_imu", self.reference_imu), ("gnss", self.gnss),
                                  ("gnss_velocity", self.gnss_velocity))
                if v}


def _open(path):
    try:
        return open(path, "rb")
    except OSError as exc:
        raise MemscalError(f"{path}: cannot open ROS 2 bag: {exc.strerror}") from None


def list_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """topic -> (schema name, message count), from the bag's summary, or for a bag without
    one (recording cut off) by reading it through up to where it ends."""
    with _open(path) as f:
        try:
            summary = make_reader(f).get_summary()
        except (McapError, ValueError, EOFError):
            summary = None  # cut or damaged at the end: scan instead
    if summary is None or not summary.channels:
        return _scan_topics(path)
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    out = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        out[ch.topic] = (schema.name if schema else "", counts.get(cid, 0))
    return out


def _scan_topics(path) -> dict[str, tuple[str, int]]:
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    counts: dict[int, int] = {}
    with _open(path) as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, rec.schema_id)
                elif isinstance(rec, Message):
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
        except EndOfFile:
            pass
        except (McapError, ValueError) as exc:
            raise MemscalError(f"{path}: not a readable MCAP file: {exc}") from None
    if not channels:
        raise MemscalError(f"{path}: no channels: not a ROS 2 MCAP bag, or cut before its "
                           "first channel")
    return {topic: (schemas.get(sid, ""), counts.get(cid, 0))
            for cid, (topic, sid) in channels.items()}


class _Rows:
    """One topic's stamps (int64 ns) and extracted values, in arrays sized from the bag's
    message count (grown if the count was short): ~90 bytes per message, not ~400 as
    Python tuples would take."""

    def __init__(self, capacity: int, width: int) -> None:
        self.n = 0
        self.t_ns = np.empty(max(capacity, 16), dtype=np.int64)
        self.values = np.empty((max(capacity, 16), width), dtype=np.float64)

    def append(self, t_ns: int, row: tuple) -> None:
        if self.n == self.t_ns.size:
            self.t_ns = np.resize(self.t_ns, 2 * self.n)
            self.values = np.resize(self.values, (2 * self.n, self.values.shape[1]))
        self.t_ns[self.n] = t_ns
        self.values[self.n] = row
        self.n += 1


def _stamp_ns(decoded, message, time_source: str) -> int:
    """Message time in integer ns (exact; float64 seconds of Unix time resolve 0.24 us)."""
    if time_source == "log":
        return message.log_time
    s = decoded.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec


def _imu_row(m) -> tuple:
    return (m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z,
            m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z,
            m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z)


def _fix_row(m) -> tuple:
    c = m.position_covariance
    return (m.latitude, m.longitude, m.altitude, c[0], c[4], c[8], m.position_covariance_type)


def _odom_row(m) -> tuple:
    o, v = m.pose.pose.orientation, m.twist.twist.linear
    return (o.w, o.x, o.y, o.z, v.x, v.y, v.z)


# velocity rows: orientation w x y z (0:4), twist.linear (4:7), the covariance's linear
# block row-major (7:16), 1.0 if the twist is in the ENU world frame else 0.0 (16)
_VEL_WIDTH = 17
_NO_COV = (0.0,) * 9


def _lin_cov(c) -> tuple:
    return (c[0], c[1], c[2], c[6], c[7], c[8], c[12], c[13], c[14])


def _twist_row(m) -> tuple:
    v = m.twist.linear
    return (1.0, 0.0, 0.0, 0.0, v.x, v.y, v.z, *_NO_COV, 1.0)


def _twist_cov_row(m) -> tuple:
    v = m.twist.twist.linear
    return (1.0, 0.0, 0.0, 0.0, v.x, v.y, v.z, *_lin_cov(m.twist.covariance), 1.0)


def _odom_vel_row(m) -> tuple:
    world = m.child_frame_id in ("", m.header.frame_id)
    return (*_odom_row(m), *_lin_cov(m.twist.covariance), 1.0 if world else 0.0)


_EXTRACT = {IMU_TYPE: _imu_row, FIX_TYPE: _fix_row, ODOM_TYPE: _odom_row,
            TWIST_TYPE: _twist_row, TWIST_COV_TYPE: _twist_cov_row}
_WIDTH = {IMU_TYPE: 10, FIX_TYPE: 7, ODOM_TYPE: 7, TWIST_TYPE: _VEL_WIDTH,
          TWIST_COV_TYPE: _VEL_WIDTH}
_ALLOWED = {"mems": (IMU_TYPE,), "reference_imu": (IMU_TYPE,), "reference_fix": (FIX_TYPE,),
            "gnss": (FIX_TYPE,), "reference_attitude": (ODOM_TYPE, IMU_TYPE),
            "gnss_velocity": (TWIST_TYPE, TWIST_COV_TYPE, ODOM_TYPE)}


def _extractor(topic: str, schema: str, topics: Ros2Topics) -> tuple[Callable, int]:
    """(row function, width) of a topic: an Odometry read as the GNSS velocity also keeps
    its twist covariance and frame (its first 7 values serve a reference attitude too)."""
    if schema == ODOM_TYPE and topic == topics.gnss_velocity:
        return _odom_vel_row, _VEL_WIDTH
    return _EXTRACT[schema], _WIDTH[schema]


def _read(path, topics: Ros2Topics, progress) -> tuple[dict[str, _Rows], dict[str, str]]:
    available = list_topics(path)
    selected = topics.selected()
    types = {}
    for role, topic in selected.items():
        if topic not in available:
            listing = ", ".join(f"{t} ({s})" for t, (s, _) in sorted(available.items()))
            raise MemscalError(f"{path}: no topic {topic!r} (for {role}); the bag has: "
                               f"{listing}")
        schema = available[topic][0]
        if schema not in _ALLOWED[role]:
            raise MemscalError(f"{path}: topic {topic} is {schema}; {role} needs "
                               f"{' or '.join(_ALLOWED[role])}")
        types[topic] = schema
    total = sum(available[t][1] for t in set(selected.values())) or 1
    extract = {t: _extractor(t, schema, topics) for t, schema in types.items()}
    rows = {t: _Rows(available[t][1], width) for t, (_, width) in extract.items()}
    done = 0
    with _open(path) as f:
        # streamed in file order: the seeking reader holds every message index (~0.5 GB for
        # an hour); each topic is sorted by time afterwards
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        try:
            for _, channel, message, decoded in reader.iter_decoded_messages(
                    topics=list(types), log_time_order=False):
                rows[channel.topic].append(_stamp_ns(decoded, message, topics.time_source),
                                           extract[channel.topic][0](decoded))
                done += 1
                if progress is not None and done % 20000 == 0:
                    progress("decode", done / total)
        except EndOfFile:
            pass  # a bag cut off while recording: everything up to the cut is used
        except (McapError, ValueError, EOFError, IndexError) as exc:
            raise MemscalError(f"{path}: cannot decode message {done + 1} of the selected "
                               f"topics: {exc}") from None
    if progress is not None:
        progress("decode", 1.0)
    return rows, types


def _arrays_ns(path, topic: str, r: _Rows) -> tuple[np.ndarray, np.ndarray]:
    """(times in int64 ns, rows) sorted by time; repeated stamps are an error."""
    if not r.n:
        raise MemscalError(f"{path}: topic {topic} has no messages")
    t, a = r.t_ns[:r.n], r.values[:r.n]
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    if np.any(np.diff(t) == 0):
        i = int(np.argmax(np.diff(t) == 0))
        raise MemscalError(f"{path}: topic {topic} has two messages stamped {t[i]} ns")
    return t, a


def _imu(path, topic, r: _Rows, frame: str, rate_hz: float | None) -> ImuSamples:
    t_ns, a = _arrays_ns(path, topic, r)
    gyro, accel = a[:, 0:3], a[:, 3:6]
    if frame == "flu":
        gyro, accel = flu_to_frd(gyro), flu_to_frd(accel)
    elif frame != "frd":
        raise MemscalError(f"IMU frame {frame!r}: expected flu (ROS REP 103) or frd")
    dt = np.diff(t_ns) * 1e-9                       # exact differences of the stamps
    first = 1.0 / rate_hz if rate_hz else float(np.median(dt)) if dt.size else 0.0
    dt = np.concatenate([[first], dt])
    return ImuSamples(t_ns * 1e-9, gyro * dt[:, None], accel * dt[:, None])


def _fix_sigma(a: np.ndarray) -> np.ndarray | None:
    if not np.all(a[:, 6] > 0):  # COVARIANCE_TYPE_UNKNOWN somewhere
        return None
    # ENU diagonal -> sigma north, east, down
    return np.sqrt(np.maximum(np.column_stack([a[:, 4], a[:, 3], a[:, 5]]), 0.0))


def _fix_velocity(t, lat, lon, h) -> np.ndarray:
    """NED velocity (m/s) from geodetic positions by central differences."""
    m, n = earth.principal_radii(lat)
    dn = np.gradient(lat, t) * (m + h)
    de = np.gradient(lon, t) * (n + h) * np.cos(lat)
    dd = -np.gradient(h, t)
    return np.column_stack([dn, de, dd])


def _gnss_velocity(path, topic: str, r: _Rows,
                   fix_ns: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(NED velocity (N, 3), m/s, its 1-sigma (N, 3) or None) at the fix stamps (int64 ns):
    the nearest velocity message within half the median fix interval, else NaN; (None,
    None) if no fix has one. Sigmas only where every fix has a velocity whose covariance
    diagonal is positive."""
    tv, a = _arrays_ns(path, topic, r)
    j = np.searchsorted(tv, fix_ns)
    lo, hi = np.clip(j - 1, 0, tv.size - 1), np.clip(j, 0, tv.size - 1)
    pick = np.where(np.abs(tv[hi] - fix_ns) < np.abs(tv[lo] - fix_ns), hi, lo)
    half_ns = float(np.median(np.diff(fix_ns))) / 2.0 if fix_ns.size > 1 else 0.0
    ok = np.abs(tv[pick] - fix_ns) <= half_ns
    if not ok.any():
        return None, None
    m = a[pick[ok]]
    world = m[:, 16] > 0.5
    bad = ~world & (np.abs(np.linalg.norm(m[:, 0:4], axis=1) - 1.0) > 1e-3)
    if bad.any():
        k = int(np.flatnonzero(ok)[np.argmax(bad)])
        raise MemscalError(f"{path}: topic {topic}: an Odometry twist in its child frame "
                           f"needs the pose orientation, which is not a unit quaternion at "
                           f"{tv[pick[k]]} ns (a twist in ENU: child_frame_id empty or equal "
                           "to header.frame_id)")
    v, cov = twist_to_ned(m[:, 4:7], m[:, 7:16].reshape(-1, 3, 3), m[:, 0:4], world)
    vel = np.full((fix_ns.size, 3), np.nan)
    vel[ok] = v
    sigma = None
    if ok.all() and np.all(m[:, [7, 11, 15]] > 0):
        sigma = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    return vel, sigma


def import_ros2(path: str | os.PathLike, topics: Ros2Topics, mems_rate_hz: float | None = None,
                reference_imu_rate_hz: float | None = None,
                progress: Callable[[str, float], None] | None = None) -> dict:
    """Read the chosen topics: {"mems": ImuSamples, "reference": ReferenceNav or None,
    "reference_imu": ImuSamples or None, "gnss": GnssFixes or None}."""
    if (topics.reference_fix is None) != (topics.reference_attitude is None):
        raise MemscalError("a ROS 2 reference needs both a NavSatFix topic (position) and an "
                           "attitude topic (Odometry or Imu)")
    if topics.gnss_velocity and not topics.gnss:
        raise MemscalError("a GNSS velocity topic needs the GNSS fix topic (NavSatFix) too")
    rows, types = _read(path, topics, progress)
    out: dict = {"mems": _imu(path, topics.mems, rows[topics.mems], topics.mems_frame,
                              mems_rate_hz),
                 "reference": None, "reference_imu": None, "gnss": None}
    if topics.reference_imu:
        out["reference_imu"] = _imu(path, topics.reference_imu, rows[topics.reference_imu],
                                    "flu", reference_imu_rate_hz)
    if topics.gnss:
        t_ns, a = _arrays_ns(path, topics.gnss, rows[topics.gnss])
        vel = vel_sigma = None
        if topics.gnss_velocity:
            vel, vel_sigma = _gnss_velocity(path, topics.gnss_velocity,
                                            rows[topics.gnss_velocity], t_ns)
        out["gnss"] = GnssFixes(t_ns * 1e-9, a[:, 0] * DEG, a[:, 1] * DEG, a[:, 2],
                                _fix_sigma(a), vel, vel_sigma)
    if topics.reference_fix:
        out["reference"] = _reference(path, topics, rows, types)
    return out


def _reference(path, topics: Ros2Topics, rows, types) -> ReferenceNav:
    tf_ns, fa = _arrays_ns(path, topics.reference_fix, rows[topics.reference_fix])
    ta_ns, aa = _arrays_ns(path, topics.reference_attitude, rows[topics.reference_attitude])
    odom = types[topics.reference_attitude] == ODOM_TYPE
    quat_cols = slice(0, 4) if odom else slice(6, 10)
    keep = (ta_ns >= tf_ns[0]) & (ta_ns <= tf_ns[-1])
    if not keep.any():
        raise MemscalError(f"{path}: attitude topic {topics.reference_attitude} and fix topic "
                           f"{topics.reference_fix} do not overlap in time")
    ta_ns, aa = ta_ns[keep], aa[keep]
    # interpolate and difference on times relative to the first fix (exact from the ns
    # stamps; absolute Unix seconds in float64 resolve only 0.24 us)
    tf, ta = (tf_ns - tf_ns[0]) * 1e-9, (ta_ns - tf_ns[0]) * 1e-9
    quat = quat_bn_from_ros(aa[:, quat_cols])
    lat = np.interp(ta, tf, fa[:, 0] * DEG)
    lon = np.interp(ta, tf, fa[:, 1] * DEG)
    h = np.interp(ta, tf, fa[:, 2])
    if odom:
        vel = quat_rotate(quat, flu_to_frd(aa[:, 4:7]))
    else:
        vf = _fix_velocity(tf, fa[:, 0] * DEG, fa[:, 1] * DEG, fa[:, 2])
        vel = np.column_stack([np.interp(ta, tf, vf[:, j]) for j in range(3)])
    sigma = _fix_sigma(fa)
    if sigma is not None:
        sigma = np.column_stack([np.interp(ta, tf, sigma[:, j]) for j in range(3)])
    return ReferenceNav(ta_ns * 1e-9, lat, lon, h, vel, quat, sigma)


# -- export ------------------------------------------------------------------------------------
def _time_msg(t: float) -> dict:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _header(t: float, frame_id: str) -> dict:
    return {"stamp": _time_msg(t), "frame_id": frame_id}


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q) -> dict:
    return {"w": float(q[0]), "x": float(q[1]), "y": float(q[2]), "z": float(q[3])}


def _write_imu(w: Ros2Writer, schema, topic: str, imu: ImuSamples, rate_hz: float,
               frame_id: str) -> None:
    dt = np.diff(imu.time_s, prepend=imu.time_s[0] - 1.0 / rate_hz)
    gyro = flu_to_frd(imu.dtheta_rad / dt[:, None])
    accel = flu_to_frd(imu.dvel_m_s / dt[:, None])
    unknown = [-1.0] + [0.0] * 8
    for k, t in enumerate(imu.time_s):
        ns = round(t * 1e9)
        w.write_message(topic, schema, {
            "header": _header(t, frame_id), "orientation": _quat((1.0, 0, 0, 0)),
            "orientation_covariance": unknown, "angular_velocity": _vec(gyro[k]),
            "angular_velocity_covariance": [0.0] * 9, "linear_acceleration": _vec(accel[k]),
            "linear_acceleration_covariance": [0.0] * 9}, log_time=ns, publish_time=ns)


def _write_fixes(w: Ros2Writer, schema, topic, t, lat, lon, h, sigma, frame_id) -> None:
    for k, tk in enumerate(t):
        cov = [0.0] * 9
        if sigma is not None:  # NED sigma -> ENU diagonal variances
            cov[0], cov[4], cov[8] = sigma[k, 1] ** 2, sigma[k, 0] ** 2, sigma[k, 2] ** 2
        ns = round(tk * 1e9)
        w.write_message(topic, schema, {
            "header": _header(tk, frame_id), "status": {"status": 0, "service": 1},
            "latitude": float(lat[k] / DEG), "longitude": float(lon[k] / DEG),
            "altitude": float(h[k]), "position_covariance": cov,
            "position_covariance_type": 2 if sigma is not None else 0},
            log_time=ns, publish_time=ns)


def _write_gnss_velocity(w: Ros2Writer, schema, msg_type: str, topic: str,
                         g: GnssFixes) -> None:
    """GNSS NED velocities as ENU twists (rows with NaN skipped); TwistWithCovarianceStamped
    and Odometry carry the sigmas as ENU variances; Odometry's twist is in ENU (child frame
    = header frame)."""
    v_enu = enu_to_ned(g.vel_ned_m_s)            # the swap is its own inverse
    s = g.vel_sigma_m_s
    for k, t in enumerate(g.time_s):
        if not np.all(np.isfinite(v_enu[k])):
            continue
        ns = round(t * 1e9)
        twist = {"linear": _vec(v_enu[k]), "angular": _vec((0, 0, 0))}
        cov = [0.0] * 36
        if s is not None:
            cov[0], cov[7], cov[14] = s[k, 1] ** 2, s[k, 0] ** 2, s[k, 2] ** 2
        if msg_type == TWIST_TYPE:
            msg = {"header": _header(t, "gnss_antenna"), "twist": twist}
        elif msg_type == TWIST_COV_TYPE:
            msg = {"header": _header(t, "gnss_antenna"),
                   "twist": {"twist": twist, "covariance": cov}}
        else:
            msg = {"header": _header(t, "map"), "child_frame_id": "map",
                   "pose": {"pose": {"position": _vec((0, 0, 0)),
                                     "orientation": _quat((1.0, 0, 0, 0))},
                            "covariance": [0.0] * 36},
                   "twist": {"twist": twist, "covariance": cov}}
        w.write_message(topic, schema, msg, log_time=ns, publish_time=ns)


_VEL_MSGDEF = {TWIST_TYPE: TWISTSTAMPED_MSGDEF, TWIST_COV_TYPE: TWISTCOVSTAMPED_MSGDEF,
               ODOM_TYPE: ODOMETRY_MSGDEF}


def export_ros2(log: CalibrationLog, path: str | os.PathLike, mems_topic: str = "/imu/data",
                reference_prefix: str = "/reference", gnss_topic: str = "/gnss/fix",
                gnss_velocity_topic: str | None = None,
                gnss_velocity_type: str = TWIST_COV_TYPE) -> None:
    """Write a log as a ROS 2 bag: MEMS and reference IMU as Imu (FLU), the reference (if
    any) as Odometry (orientation FLU-to-ENU, twist in the body frame) plus NavSatFix, GNSS
    as NavSatFix and, with ``gnss_velocity_topic``, its velocity as ``gnss_velocity_type``
    (TWIST_TYPE, TWIST_COV_TYPE or ODOM_TYPE; ENU); stamps = log times."""
    if gnss_velocity_type not in _VEL_MSGDEF:
        raise ValueError(f"gnss_velocity_type {gnss_velocity_type!r}: one of "
                         f"{', '.join(_VEL_MSGDEF)}")
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        imu_schema = w.register_msgdef(IMU_TYPE, IMU_MSGDEF)
        fix_schema = w.register_msgdef(FIX_TYPE, NAVSATFIX_MSGDEF)
        odom_schema = w.register_msgdef(ODOM_TYPE, ODOMETRY_MSGDEF)
        g = log.gnss
        vel = gnss_velocity_topic and g is not None and g.vel_ned_m_s is not None
        if vel:
            vel_schema = (odom_schema if gnss_velocity_type == ODOM_TYPE else
                          w.register_msgdef(gnss_velocity_type, _VEL_MSGDEF[gnss_velocity_type]))
        meta = log.metadata
        _write_imu(w, imu_schema, mems_topic, log.mems, meta.mems_rate_hz, "mems_imu")
        if log.reference_imu is not None:
            _write_imu(w, imu_schema, f"{reference_prefix}/imu", log.reference_imu,
                       meta.reference_imu_rate_hz or 100.0, "base_link")
        if log.reference is not None:
            _write_reference(w, fix_schema, odom_schema, reference_prefix, log.reference)
        if g is not None:
            _write_fixes(w, fix_schema, gnss_topic, g.time_s, g.lat_rad, g.lon_rad, g.height_m,
                         g.pos_sigma_m, "gnss_antenna")
        if vel:
            _write_gnss_velocity(w, vel_schema, gnss_velocity_type, gnss_velocity_topic, g)
        w.finish()


def _write_reference(w: Ros2Writer, fix_schema, odom_schema, prefix: str,
                     r: ReferenceNav) -> None:
    q_ros = quat_ros_from_bn(r.quat_bn)
    v_body_flu = flu_to_frd(quat_rotate(r.quat_bn * [1, -1, -1, -1], r.vel_ned_m_s))
    _write_fixes(w, fix_schema, f"{prefix}/fix", r.time_s, r.lat_rad, r.lon_rad,
                 r.height_m, r.pos_sigma_m, "base_link")
    for k, t in enumerate(r.time_s):
        ns = round(t * 1e9)
        w.write_message(f"{prefix}/odom", odom_schema, {
            "header": _header(t, "map"), "child_frame_id": "base_link",
            "pose": {"pose": {"position": _vec((0, 0, 0)), "orientation": _quat(q_ros[k])},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": _vec(v_body_flu[k]), "angular": _vec((0, 0, 0))},
                      "covariance": [0.0] * 36}}, log_time=ns, publish_time=ns)

