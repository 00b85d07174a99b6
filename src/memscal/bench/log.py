"""Bench-log files: MCAP (layout in docs/bench.md) and CSV (e.g. the imucal format).

MCAP layout (``memscal.bench/1``), built on memscal.io.schemas / memscal.io.cdr:
- Metadata record ``memscal.bench``: every value JSON text: format, unit_serial, imu_model,
  rate_hz, lat_rad, height_m, source, extra, and optionally segments (the memscal segment
  list, docs/bench.md);
- topic ``/bench/imu``: ImuIncrementBatch (the drive log's MEMS schema), sensor axes;
- topic ``/bench/table``: TableBatch (time_s, angle_rad, rate_rad_s), optional.

Public names: read_bench_log, write_bench_log, read_bench_csv, BENCH_FORMAT, TOPIC_IMU,
TOPIC_TABLE, TABLE_BATCH.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from memscal import __version__
from memscal.bench.segments import Segment, segments_from_json, segments_to_json
from memscal.bench.session import BenchSession
from memscal.errors import LogFormatError, MemscalError
from memscal.io import schemas as S
from memscal.io.cdr import CdrError, decode_batch, encode_batch
from memscal.io.reader import MCAP_MAGIC
from memscal.units import DEG_S, G0

BENCH_FORMAT = "memscal.bench/1"
METADATA_RECORD = "memscal.bench"
TOPIC_IMU = "/bench/imu"
TOPIC_TABLE = "/bench/table"
BATCH = 1000

TABLE_BATCH = S.BatchSchema(
    "memscal_msgs/msg/TableBatch",
    "memscal bench log (memscal.bench/1): N turntable readouts.",
    (S.Field("time_s", "<f8", 1, False, "readout time on the log's time base, s"),
     S.Field("angle_rad", "<f8", 1, False, "table angle about its axis, rad"),
     S.Field("rate_rad_s", "<f8", 1, True, "table rate about its axis, rad/s")))

_META_KEYS = ("unit_serial", "imu_model", "rate_hz", "lat_rad", "height_m", "source", "extra")


def write_bench_log(path: str | os.PathLike, session: BenchSession,
                    segments: list[Segment] | None = None) -> None:
    """Write a bench session (and optionally its segment list) as one MCAP file."""
    path = Path(path)
    record = {"format": json.dumps(BENCH_FORMAT)}
    for key in _META_KEYS:
        record[key] = json.dumps(getattr(session, key), default=S.json_default)
    if segments is not None:
        record["segments"] = json.dumps(segments_to_json(segments)["segments"])
    try:
        fh = open(path, "wb")
    except OSError as exc:
        raise MemscalError(f"cannot create bench log {path}: {exc.strerror}") from None
    with fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"memscal {__version__}")
        w.add_metadata(METADATA_RECORD, record)
        channels = [(TOPIC_IMU, S.IMU_INCREMENTS, {
            "time_s": session.time_s, "dtheta_rad": session.dtheta_rad,
            "dvel_m_s": session.dvel_m_s, "counter": None, "temperature_c": None})]
        if session.table_time_s is not None:
            channels.append((TOPIC_TABLE, TABLE_BATCH, {
                "time_s": session.table_time_s, "angle_rad": session.table_angle_rad,
                "rate_rad_s": session.table_rate_rad_s}))
        for topic, schema, arrays in channels:
            sid = w.register_schema(schema.name, S.SCHEMA_ENCODING, schema.text.encode())
            cid = w.register_channel(topic, S.MESSAGE_ENCODING, sid)
            t = arrays["time_s"]
            for seq, a in enumerate(range(0, t.size, BATCH)):
                b = min(a + BATCH, t.size)
                part = {k: None if v is None else v[a:b] for k, v in arrays.items()}
                ns = S.ns_from_s(float(t[a]))
                w.add_message(cid, log_time=ns, data=encode_batch(schema, part, b - a),
                              publish_time=ns, sequence=seq)
        w.finish()


def _parse_metadata(record: dict[str, str], origin: str) -> dict:
    values = {}
    for key, text in record.items():
        try:
            values[key] = json.loads(text)
        except ValueError:
            raise LogFormatError(f"{origin}: metadata {METADATA_RECORD!r} key {key!r} is not "
                                 "JSON") from None
    fmt = values.get("format")
    prefix = BENCH_FORMAT.split("/")[0] + "/"
    if not isinstance(fmt, str) or not fmt.startswith(prefix):
        raise LogFormatError(f"{origin}: format {fmt!r} is not a memscal bench log "
                             f"(expected {BENCH_FORMAT!r})")
    if fmt[len(prefix):].split(".")[0] != "1":
        raise LogFormatError(f"{origin}: bench log format {fmt} is not supported (this "
                             f"memscal reads {BENCH_FORMAT})")
    for key in ("rate_hz", "lat_rad"):
        if not isinstance(values.get(key), int | float):
            raise LogFormatError(f"{origin}: metadata {key} is missing or not a number")
    return values


def read_bench_log(path: str | os.PathLike) -> tuple[BenchSession, list[Segment] | None]:
    """Read a bench MCAP file: (session, segments stored in it or None)."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open bench log ({exc.strerror})") from None
    with fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogFormatError(f"{path}: not an MCAP file (bad magic bytes)")
        size = fh.seek(0, os.SEEK_END)
        fh.seek(size - len(MCAP_MAGIC))
        if size < 2 * len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogFormatError(f"{path}: truncated bench log: no MCAP footer after {size} "
                                 "bytes (the writer did not finish; write the session again)")
        fh.seek(0)
        try:
            reader = make_reader(fh)
            meta = next((m for m in reader.iter_metadata() if m.name == METADATA_RECORD),
                        None)
            if meta is None:
                raise LogFormatError(f"{path}: no {METADATA_RECORD!r} metadata record: not a "
                                     "memscal bench log")
            values = _parse_metadata(dict(meta.metadata), str(path))
            parts: dict[str, list[dict]] = {TOPIC_IMU: [], TOPIC_TABLE: []}
            schemas = {TOPIC_IMU: S.IMU_INCREMENTS, TOPIC_TABLE: TABLE_BATCH}
            for _, channel, message in reader.iter_messages(topics=list(parts)):
                try:
                    _, arrays = decode_batch(schemas[channel.topic], message.data)
                except CdrError as exc:
                    raise LogFormatError(
                        f"{path}: channel {channel.topic}, message at "
                        f"{message.log_time * 1e-9:.3f} s: {exc}") from None
                parts[channel.topic].append(arrays)
        except LogFormatError:
            raise
        except Exception as exc:  # the mcap library's own errors on a damaged file
            raise LogFormatError(f"{path}: cannot read MCAP ({type(exc).__name__}: "
                                 f"{exc})") from None
    if not parts[TOPIC_IMU]:
        raise LogFormatError(f"{path}: channel {TOPIC_IMU} has no samples")

    def cat(topic, name):
        arrs = [p[name] for p in parts[topic]]
        return None if any(a is None for a in arrs) else np.concatenate(arrs)

    table = {}
    if parts[TOPIC_TABLE]:
        table = {"table_time_s": cat(TOPIC_TABLE, "time_s"),
                 "table_angle_rad": cat(TOPIC_TABLE, "angle_rad"),
                 "table_rate_rad_s": cat(TOPIC_TABLE, "rate_rad_s")}
    session = BenchSession(
        time_s=cat(TOPIC_IMU, "time_s"), dtheta_rad=cat(TOPIC_IMU, "dtheta_rad"),
        dvel_m_s=cat(TOPIC_IMU, "dvel_m_s"), rate_hz=float(values["rate_hz"]),
        lat_rad=float(values["lat_rad"]), height_m=float(values.get("height_m", 0.0)),
        unit_serial=str(values.get("unit_serial", "")),
        imu_model=str(values.get("imu_model", "")), source=str(values.get("source", "")),
        extra=values.get("extra") or {}, **table)
    if np.any(np.diff(session.time_s) <= 0):
        k = int(np.flatnonzero(np.diff(session.time_s) <= 0)[0]) + 1
        raise LogFormatError(f"{path}: channel {TOPIC_IMU}: time does not increase at sample "
                             f"{k} (t = {session.time_s[k]:.6f} s)")
    segments = None
    if "segments" in values:
        segments = segments_from_json({"segments": values["segments"]}, session.time_s, str(path))
    return session, segments


_GYRO_UNITS = {"deg/s": DEG_S, "rad/s": 1.0}
_ACCEL_UNITS = {"m/s^2": 1.0, "m/s2": 1.0, "g": G0}
_GYRO_COLS = (("gyr_x", "gyr_y", "gyr_z"), ("gyro_x", "gyro_y", "gyro_z"))
_ACCEL_COLS = (("acc_x", "acc_y", "acc_z"), ("accel_x", "accel_y", "accel_z"))


def _columns(header: list[str], options, what: str, path) -> list[int]:
    for names in options:
        if all(n in header for n in names):
            return [header.index(n) for n in names]
    raise MemscalError(f"{path}: no {what} columns; expected one of "
                       f"{' / '.join(','.join(o) for o in options)} in the header")


def read_bench_csv(path: str | os.PathLike, lat_deg: float, height_m: float = 0.0,
                   rate_hz: float | None = None, gyro_unit: str = "deg/s",
                   accel_unit: str = "m/s^2", unit_serial: str = "",
                   imu_model: str = "") -> BenchSession:
    """Read a bench session from CSV with a header row: columns gyr_x, gyr_y, gyr_z (or
    gyro_*) in ``gyro_unit`` ("deg/s" or "rad/s") and acc_x, acc_y, acc_z (or accel_*) in
    ``accel_unit`` ("m/s^2" or "g"), sensor axes; an optional time column ``time_s`` (s),
    else ``rate_hz`` gives sample k the time (k+1)/rate_hz. Values are mean rates over each
    sample (imucal's format: 102.4 Hz, deg/s, m/s^2). The bench latitude (deg) and height
    (m) give gravity and the Earth rate."""
    path = Path(path)
    if gyro_unit not in _GYRO_UNITS or accel_unit not in _ACCEL_UNITS:
        raise MemscalError(f"units: gyro in {sorted(_GYRO_UNITS)}, accel in "
                           f"{sorted(_ACCEL_UNITS)}; got {gyro_unit!r}, {accel_unit!r}")
    try:
        with open(path, encoding="utf-8") as fh:
            header = [h.strip() for h in fh.readline().strip().split(",")]
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except OSError as exc:
        raise MemscalError(f"{path}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise MemscalError(f"{path}: not a numeric CSV after the header ({exc})") from None
    if data.shape[0] < 2 or data.shape[1] != len(header):
        raise MemscalError(f"{path}: {data.shape[0]} rows of {data.shape[1]} values for a "
                           f"header of {len(header)} columns")
    if not np.all(np.isfinite(data)):
        row = int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])
        raise MemscalError(f"{path}: line {row + 2} holds NaN or inf")
    gyro = data[:, _columns(header, _GYRO_COLS, "gyro", path)] * _GYRO_UNITS[gyro_unit]
    accel = data[:, _columns(header, _ACCEL_COLS, "accel", path)] * _ACCEL_UNITS[accel_unit]
    if "time_s" in header:
        t = data[:, header.index("time_s")]
        if np.any(np.diff(t) <= 0):
            raise MemscalError(f"{path}: column time_s does not increase")
        rate = rate_hz or float(1.0 / np.median(np.diff(t)))
    elif rate_hz is None:
        raise MemscalError(f"{path}: no time_s column; give the sample rate (rate_hz)")
    else:
        rate = float(rate_hz)
        t = np.arange(1, data.shape[0] + 1) / rate
    dt = 1.0 / rate
    return BenchSession(time_s=t, dtheta_rad=gyro * dt, dvel_m_s=accel * dt, rate_hz=rate,
                        lat_rad=np.deg2rad(lat_deg), height_m=height_m,
                        unit_serial=unit_serial, imu_model=imu_model,
                        source=f"CSV {path.name}")
