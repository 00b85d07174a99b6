"""What a memscal calibration log contains: topics, ros2msg schemas, the metadata record.

The format is specified in docs/log-format.md; this module is its single source of truth in
code. Every data topic carries *batches* of samples: one CDR message holds N samples of each
field as a flat ``float64[]`` (or ``uint32[]``) array, row-major for per-sample vectors
(``(N, 3)`` becomes ``[x0, y0, z0, x1, ...]``). An optional field is an empty array when absent.

Public names:
    FORMAT, FORMAT_MAJOR             format version string stored in the metadata record
    METADATA_RECORD, STATS_RECORD    names of the MCAP Metadata records
    TOPIC_MEMS, TOPIC_REFERENCE, TOPIC_REFERENCE_IMU, TOPIC_GNSS, TOPIC_METADATA
    Field, BatchSchema               field and message descriptions (name, dtype, width)
    IMU_INCREMENTS, IMU_RATES, REFERENCE_NAV, GNSS_FIX   the four batch schemas
    TOPIC_SCHEMAS                    topic -> schemas accepted on it
    DATA_TOPICS, REQUIRED_TOPICS, REFERENCE_TOPICS
    metadata_to_record(LogMetadata) -> dict[str, str]
    metadata_from_record(dict[str, str], source) -> (LogMetadata, format string)
    metadata_to_dict(LogMetadata) -> dict; json_default; check_format(fmt, source)
    ns_from_s(t) -> int       MCAP log_time of a sample time

Units are SI and in the field names (rad, m/s, m/s^2, rad/s, s, deg C); body axes FRD,
navigation frame NED, quaternion ``[w, x, y, z]`` body-to-NED (see memscal.io.records).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from memscal.errors import LogFormatError
from memscal.io.records import LogMetadata

#: Format version written into every log; readers refuse another major version.
FORMAT = "memscal.log/1"
FORMAT_MAJOR = 1
FORMAT_PREFIX = "memscal.log/"

#: MCAP Metadata record with the LogMetadata fields (written first, right after the header).
METADATA_RECORD = "memscal.log"
#: MCAP Metadata record written on close: per-topic message/sample counts and time range.
STATS_RECORD = "memscal.log.stats"

TOPIC_MEMS = "/mems/imu"
TOPIC_REFERENCE = "/reference/nav"
TOPIC_REFERENCE_IMU = "/reference/imu"
TOPIC_GNSS = "/gnss/fix"
#: JSON copy of the metadata for viewers (Foxglove Raw Messages); readers ignore it.
TOPIC_METADATA = "/memscal/metadata"

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
METADATA_SCHEMA_NAME = "memscal_msgs/LogMetadata"
#: Schema of JSON diagnostics topics (LogWriter.write_json, e.g. /capture/clock)
JSON_SCHEMA_NAME = "memscal_msgs/Json"

_ROS_TYPE = {"<f8": "float64", "<u4": "uint32"}


@dataclass(frozen=True)
class Field:
    """One array field of a batch message: ``width`` values per sample of dtype ``dtype``."""

    name: str
    dtype: str            # numpy little-endian dtype string, "<f8" or "<u4"
    width: int            # values per sample (1, 3 or 4)
    optional: bool
    doc: str

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class BatchSchema:
    """A ros2msg message type made only of sequence fields, one value block per sample."""

    name: str
    doc: str
    fields: tuple[Field, ...]

    @property
    def text(self) -> str:
        """The ros2msg schema text stored in the MCAP Schema record."""
        lines = [f"# {line}" if line else "#" for line in self.doc.splitlines()]
        for f in self.fields:
            size = "N" if f.width == 1 else f"N*{f.width}"
            extra = ", empty if absent" if f.optional else ""
            lines.append(f"{_ROS_TYPE[f.dtype]}[] {f.name}  # ({size}{extra}) {f.doc}")
        return "\n".join(lines) + "\n"

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


def _f(name: str, width: int, doc: str, optional: bool = False, dtype: str = "<f8") -> Field:
    return Field(name, dtype, width, optional, doc)


_TIME = _f("time_s", 1, "sample time on the log's time base (metadata time_base), s")
_IMU_TAIL = (
    _f("counter", 1, "device sample counter, wraps at 2^32", True, "<u4"),
    _f("temperature_c", 1, "sensor temperature, deg C", True),
)

IMU_INCREMENTS = BatchSchema(
    "memscal_msgs/msg/ImuIncrementBatch",
    "memscal calibration log (memscal.log/1): a batch of N IMU samples in sensor axes FRD.\n"
    "Sample k holds the increments over (time_s[k-1], time_s[k]]. Vectors are row-major.",
    (_TIME,
     _f("dtheta_rad", 3, "angle increments x, y, z (integral of angular rate), rad"),
     _f("dvel_m_s", 3, "velocity increments x, y, z (integral of specific force), m/s"),
     *_IMU_TAIL))

IMU_RATES = BatchSchema(
    "memscal_msgs/msg/ImuRateBatch",
    "memscal calibration log (memscal.log/1): a batch of N IMU samples in sensor axes FRD,\n"
    "as mean rates over (time_s[k-1], time_s[k]]; readers convert to increments rate*dt.",
    (_TIME,
     _f("rate_rad_s", 3, "angular rate x, y, z, rad/s"),
     _f("specific_force_m_s2", 3, "specific force x, y, z, m/s^2"),
     *_IMU_TAIL))

REFERENCE_NAV = BatchSchema(
    "memscal_msgs/msg/ReferenceNavBatch",
    "memscal calibration log (memscal.log/1): N reference INS/GNSS solutions.\n"
    "WGS-84 geodetic position, NED velocity, body(FRD)-to-NED quaternion [w, x, y, z].",
    (_TIME,
     _f("lat_rad", 1, "geodetic latitude, rad"),
     _f("lon_rad", 1, "longitude, rad"),
     _f("height_m", 1, "ellipsoidal height, m"),
     _f("vel_ned_m_s", 3, "velocity north, east, down, m/s"),
     _f("quat_bn", 4, "body-to-NED attitude quaternion w, x, y, z"),
     _f("pos_sigma_m", 3, "1-sigma position error north, east, down, m", True),
     _f("vel_sigma_m_s", 3, "1-sigma velocity error north, east, down, m/s", True),
     _f("att_sigma_rad", 3, "1-sigma roll, pitch, heading error, rad", True)))

GNSS_FIX = BatchSchema(
    "memscal_msgs/msg/GnssFixBatch",
    "memscal calibration log (memscal.log/1): N GNSS receiver fixes (antenna position).",
    (_TIME,
     _f("lat_rad", 1, "geodetic latitude, rad"),
     _f("lon_rad", 1, "longitude, rad"),
     _f("height_m", 1, "ellipsoidal height, m"),
     _f("pos_sigma_m", 3, "1-sigma position error north, east, down, m", True),
     _f("vel_ned_m_s", 3, "velocity north, east, down, m/s", True),
     _f("vel_sigma_m_s", 3, "1-sigma velocity error north, east, down, m/s", True)))

#: Schemas a reader accepts on each memscal topic (the first one is what the writer uses).
TOPIC_SCHEMAS: dict[str, tuple[BatchSchema, ...]] = {
    TOPIC_MEMS: (IMU_INCREMENTS, IMU_RATES),
    TOPIC_REFERENCE: (REFERENCE_NAV,),
    TOPIC_REFERENCE_IMU: (IMU_INCREMENTS, IMU_RATES),
    TOPIC_GNSS: (GNSS_FIX,),
}
DATA_TOPICS = tuple(TOPIC_SCHEMAS)
REQUIRED_TOPICS = (TOPIC_MEMS,)
#: A log needs one of these to calibrate against: a reference INS, or GNSS fixes alone
#: (memscal.gnss_reference).
REFERENCE_TOPICS = (TOPIC_REFERENCE, TOPIC_GNSS)
#: What each data topic is, for messages.
TOPIC_TITLES = {
    TOPIC_MEMS: "MEMS IMU samples",
    TOPIC_REFERENCE: "reference navigation solution",
    TOPIC_REFERENCE_IMU: "reference IMU increments",
    TOPIC_GNSS: "GNSS fixes",
}

#: Metadata rate field that declares each topic's nominal rate, Hz.
RATE_FIELDS = {
    TOPIC_MEMS: "mems_rate_hz",
    TOPIC_REFERENCE: "reference_rate_hz",
    TOPIC_REFERENCE_IMU: "reference_imu_rate_hz",
    TOPIC_GNSS: "gnss_rate_hz",
}

METADATA_JSON_SCHEMA = json.dumps({
    "title": "memscal calibration log metadata (memscal.log/1)",
    "type": "object",
    "properties": {"format": {"type": "string"}},
})

_REQUIRED_METADATA = ("unit_serial", "imu_model", "mems_rate_hz")


def json_default(value: Any) -> Any:
    """``json.dumps(default=...)`` for numpy arrays and scalars inside metadata."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def metadata_to_dict(meta: LogMetadata) -> dict[str, Any]:
    """LogMetadata as plain JSON-able values (arrays become lists)."""
    out: dict[str, Any] = {"format": FORMAT}
    for f in fields(LogMetadata):
        value = getattr(meta, f.name)
        out[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
    return out


def metadata_to_record(meta: LogMetadata) -> dict[str, str]:
    """The MCAP Metadata record content: every value is JSON text (strings are quoted)."""
    out = {}
    for key, value in metadata_to_dict(meta).items():
        try:
            out[key] = json.dumps(value, default=json_default, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"metadata field {key}: cannot be stored as JSON ({exc})") from exc
    return out


def check_format(fmt: Any, source: str) -> str:
    """Raise LogFormatError unless ``fmt`` is ``memscal.log/<major>[.minor]`` with our major."""
    if not isinstance(fmt, str) or not fmt.startswith(FORMAT_PREFIX):
        raise LogFormatError(f"{source}: metadata format {fmt!r} is not a memscal log format "
                             f"(expected {FORMAT!r})")
    version = fmt[len(FORMAT_PREFIX):]
    try:
        major = int(version.split(".")[0])
    except ValueError:
        raise LogFormatError(f"{source}: cannot parse log format version {fmt!r}") from None
    if major != FORMAT_MAJOR:
        raise LogFormatError(
            f"{source}: log format {fmt} is not supported: this memscal reads {FORMAT} "
            f"(major version {FORMAT_MAJOR}); use a memscal release that reads version {major}")
    return fmt


def metadata_from_record(record: dict[str, str], source: str) -> tuple[LogMetadata, str]:
    """Parse the ``memscal.log`` Metadata record; raise LogFormatError naming the key."""
    values: dict[str, Any] = {}
    for key, text in record.items():
        try:
            values[key] = json.loads(text)
        except ValueError:
            raise LogFormatError(f"{source}: metadata record {METADATA_RECORD!r}: key {key!r} "
                                 f"is not JSON: {text[:80]!r}") from None
    fmt = check_format(values.pop("format", None), source)
    known = {f.name for f in fields(LogMetadata)}
    for key in _REQUIRED_METADATA:
        if key not in values:
            raise LogFormatError(f"{source}: metadata record {METADATA_RECORD!r} lacks the "
                                 f"required key {key!r}")
    kwargs = {k: v for k, v in values.items() if k in known}
    for key in ("mems_rate_hz", "reference_rate_hz", "reference_imu_rate_hz", "gnss_rate_hz",
                "stationary_end_s", "mems_time_offset_s"):
        value = kwargs.get(key)
        if value is not None and not isinstance(value, int | float):
            raise LogFormatError(f"{source}: metadata {key} = {value!r} is not a number")
        if isinstance(value, int):
            kwargs[key] = float(value)
    for key in ("lever_arm_m", "mounting_rpy_rad"):
        value = kwargs.get(key)
        if value is not None and (not isinstance(value, list) or len(value) != 3):
            raise LogFormatError(f"{source}: metadata {key} = {value!r} is not a list of 3 "
                                 "numbers")
    try:
        meta = LogMetadata(**kwargs)
    except (TypeError, ValueError) as exc:
        raise LogFormatError(f"{source}: metadata record {METADATA_RECORD!r}: {exc}") from None
    return meta, fmt


def ns_from_s(t: float) -> int:
    """MCAP log_time for a sample time: nanoseconds, clamped to [0, 2^64-1], 0 if not finite."""
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return min(round(t * 1e9), 2**64 - 1)
