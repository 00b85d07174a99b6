"""NovAtel OEM7 / SPAN binary logs: RAWIMUSXB (IMU increments) and INSPVAXB (INS solution).

Implemented from NovAtel's public OEM7 documentation (docs.novatel.com/OEM7: "Binary"
message header, "Description of ASCII and Binary Logs with Short Headers", "32-Bit CRC",
SPAN logs "RAWIMUSX" (message ID 1462) and "INSPVAX" (message ID 1465), "Raw IMU Scale
Factors"). Encoders are included so tests and simulators can produce the same bytes.

* Long header (sync AA 44 12): header length (uint8, 28 on OEM7), message ID, message type,
  port, message length, sequence, idle time, time status, GPS week (uint16), GPS milliseconds
  of week (int32), receiver status, reserved, software version.
* Short header (sync AA 44 13), 12 bytes: message length (uint8), message ID, GPS week,
  milliseconds of week.
* CRC-32 over header and body: polynomial 0xEDB88320, reflected, initial value 0, no final
  XOR (NovAtel's CalculateBlockCRC32), little endian after the body.

RAWIMUSX body (40 bytes): IMU info, IMU type, GNSS week, GNSS seconds of week (double), IMU
status, then counts of z, -y, x velocity increments and z, -y, x angle increments (int32),
in the IMU body frame. The counts times the scale factors of the IMU type are increments
per sample (m/s, rad). INSPVAX body (126 bytes): INS status, position type, latitude and
longitude (deg), height above mean sea level (m), undulation (m, ellipsoid = MSL + undulation),
north, east, up velocity (m/s), roll, pitch, azimuth (deg, vehicle frame: roll about the
forward axis, pitch about the right axis, azimuth clockwise from north), 1-sigma latitude,
longitude, height (m), velocities (m/s), roll, pitch, azimuth (deg), extended status, time
since update.

Axes: RAWIMUSX increments are in the IMU's marked body axes; ``axes`` maps them to FRD
(default ``"y,x,-z"``: the IMU mounted with its Y axis forward and Z axis up, the SPAN
default). INSPVAX roll/pitch/azimuth are taken as the FRD roll, pitch and yaw.

Public names: NovatelDecoder, novatel_crc32, encode_rawimusx, encode_inspvax, IMU_SCALES,
RAWIMUSX_ID, INSPVAX_ID, GPS_WEEK_S
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from memscal.nav.transform import euler_to_quat
from memscal.protocols.base import FrameDecoder, ImuFrame, NavFrame, ParseResult, parse_axes
from memscal.units import DEG

RAWIMUSX_ID = 1462
INSPVAX_ID = 1465
GPS_WEEK_S = 604800.0
SYNC_LONG = b"\xaa\x44\x12"
SYNC_SHORT = b"\xaa\x44\x13"
_LONG = struct.Struct("<3sBHBBHHBBHiIHH")   # 28 bytes
_SHORT = struct.Struct("<3sBHHi")           # 12 bytes
_RAWIMUSX = struct.Struct("<BBHdI6i")       # 40 bytes
_INSPVAX = struct.Struct("<IIdddf6d9fIH")   # 126 bytes
_CRC = struct.Struct("<I")

#: IMU type (RAWIMUSX field 3) -> (angle LSB rad, velocity LSB m/s), from "Raw IMU Scale
#: Factors". Type 41 is checked in the tests against the documented RAWIMUSXA example
#: (its z count times the factor times 125 Hz is 9.86 m/s^2 at rest).
IMU_SCALES: dict[int, tuple[float, float]] = {
    31: (720.0 / 2**31 * DEG, 200.0 / 2**31),                              # ADIS16488
    41: (0.008 / 65536 / 125 * DEG, 0.200 / 65536 * 9.80665e-3 / 125),     # Epson G320N
    58: (2.0**-33, 2.0**-27),                                               # Honeywell HG4930
}


def novatel_crc32(data) -> int:
    """NovAtel's CRC-32: reflected 0xEDB88320, initial 0, no final XOR (zlib without its
    pre- and post-inversion)."""
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def _frame(header: bytes, body: bytes) -> bytes:
    data = header + body
    return data + _CRC.pack(novatel_crc32(data))


def _long_header(msg_id: int, length: int, week: int, ms: int, sequence: int = 0) -> bytes:
    return _LONG.pack(SYNC_LONG, _LONG.size, msg_id, 0, 0x20, length, sequence, 0, 180, week,
                      ms, 0, 0, 0)


def encode_rawimusx(gps_time_s: float, dtheta_sensor_rad, dvel_sensor_m_s, imu_type: int = 41,
                    imu_status: int = 0) -> bytes:
    """A RAWIMUSXB log (short header) for increments in the IMU's own axes."""
    gyro_lsb, accel_lsb = IMU_SCALES[imu_type]
    week = int(gps_time_s // GPS_WEEK_S)
    sow = gps_time_s - week * GPS_WEEK_S
    a = np.rint(np.asarray(dvel_sensor_m_s, float) / accel_lsb).astype(np.int64)
    g = np.rint(np.asarray(dtheta_sensor_rad, float) / gyro_lsb).astype(np.int64)
    body = _RAWIMUSX.pack(0, imu_type, week, sow, imu_status,
                          a[2], -a[1], a[0], g[2], -g[1], g[0])
    head = _SHORT.pack(SYNC_SHORT, len(body), RAWIMUSX_ID, week, round(sow * 1000))
    return _frame(head, body)


def encode_inspvax(gps_time_s: float, lat_rad: float, lon_rad: float, height_m: float,
                   vel_ned_m_s, rpy_rad, undulation_m: float = 0.0,
                   pos_sigma_m=(0.02, 0.02, 0.03), vel_sigma_m_s=(0.01, 0.01, 0.01),
                   att_sigma_rad=(1e-4, 1e-4, 3e-4), sequence: int = 0) -> bytes:
    """An INSPVAXB log (long header); height_m is ellipsoidal (sent as MSL + undulation)."""
    week = int(gps_time_s // GPS_WEEK_S)
    ms = round((gps_time_s - week * GPS_WEEK_S) * 1000)
    vn, ve, vd = (float(v) for v in vel_ned_m_s)
    body = _INSPVAX.pack(3, 56, lat_rad / DEG, lon_rad / DEG, height_m - undulation_m,
                         undulation_m, vn, ve, -vd, *(float(x) / DEG for x in rpy_rad),
                         *pos_sigma_m, *vel_sigma_m_s, *(float(x) / DEG for x in att_sigma_rad),
                         0, 0)
    return _frame(_long_header(INSPVAX_ID, len(body), week, ms, sequence), body)


class NovatelDecoder(FrameDecoder):
    """Decoder of NovAtel binary logs; RAWIMUSX gives ImuFrame, INSPVAX gives NavFrame, other
    logs with a good CRC are counted in ``ignored_frames``."""

    SYNC = b"\xaa\x44"
    MAX_BODY = 8192
    name = "novatel"

    def __init__(self, axes: str = "y,x,-z", gyro_lsb_rad: float | None = None,
                 accel_lsb_m_s: float | None = None) -> None:
        super().__init__()
        self.axes = parse_axes(axes)
        self.gyro_lsb_rad = gyro_lsb_rad
        self.accel_lsb_m_s = accel_lsb_m_s
        self.unknown_imu_types: set[int] = set()

    def _parse(self, buf: bytearray, start: int):
        if len(buf) - start < 3:
            return ParseResult.NEED_MORE
        kind = buf[start + 2]
        if kind == 0x12:
            if len(buf) - start < 10:
                return ParseResult.NEED_MORE
            hlen = buf[start + 3]
            msg_id, length = struct.unpack_from("<H", buf, start + 4)[0], \
                struct.unpack_from("<H", buf, start + 8)[0]
            if hlen < _LONG.size or length > self.MAX_BODY:
                return ParseResult.BAD_LENGTH
        elif kind == 0x13:
            if len(buf) - start < 6:
                return ParseResult.NEED_MORE
            hlen, length = _SHORT.size, buf[start + 3]
            msg_id = struct.unpack_from("<H", buf, start + 4)[0]
        else:
            return ParseResult.BAD_LENGTH
        end = start + hlen + length
        if len(buf) < end + 4:
            return ParseResult.NEED_MORE
        if novatel_crc32(memoryview(buf)[start:end]) != _CRC.unpack_from(buf, end)[0]:
            return ParseResult.BAD_CRC
        total = end + 4 - start
        body = start + hlen
        if msg_id == RAWIMUSX_ID and length == _RAWIMUSX.size:
            return total, self._rawimusx(buf, body)
        if msg_id == INSPVAX_ID and length == _INSPVAX.size and kind == 0x12:
            week, ms = struct.unpack_from("<Hi", buf, start + 14)
            return total, self._inspvax(buf, body, week * GPS_WEEK_S + ms / 1000.0)
        return total, None

    def _rawimusx(self, buf, body: int) -> ImuFrame | None:
        _, imu_type, week, sow, _, az, ay_neg, ax, gz, gy_neg, gx = \
            _RAWIMUSX.unpack_from(buf, body)
        gyro_lsb, accel_lsb = IMU_SCALES.get(imu_type, (self.gyro_lsb_rad, self.accel_lsb_m_s))
        gyro_lsb = self.gyro_lsb_rad or gyro_lsb
        accel_lsb = self.accel_lsb_m_s or accel_lsb
        if gyro_lsb is None or accel_lsb is None:
            self.unknown_imu_types.add(imu_type)
            return None
        dvel = self.axes @ (np.array([ax, -ay_neg, az], float) * accel_lsb)
        dtheta = self.axes @ (np.array([gx, -gy_neg, gz], float) * gyro_lsb)
        return ImuFrame(week * GPS_WEEK_S + sow, dtheta, dvel)

    def _inspvax(self, buf, body: int, t: float) -> NavFrame:
        v = _INSPVAX.unpack_from(buf, body)
        lat, lon, h_msl, und = v[2], v[3], v[4], v[5]
        vn, ve, vu, roll, pitch, azim = v[6:12]
        s = v[12:21]
        return NavFrame(t, lat * DEG, lon * DEG, h_msl + und, np.array([vn, ve, -vu]),
                        euler_to_quat(roll * DEG, pitch * DEG, azim * DEG),
                        np.array(s[0:3], float), np.array(s[3:6], float),
                        np.array(s[6:9], float) * DEG)
