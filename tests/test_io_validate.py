"""memscal.io.validate: each planted defect is found, named by channel, field and time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from io_helpers import G, make_log, make_metadata, piece
from memscal.errors import LogFormatError
from memscal.io import schemas as S
from memscal.io.reader import read_log
from memscal.io.records import ReferenceNav
from memscal.io.validate import analyze_file, analyze_log, read_validated, validate, validate_file
from memscal.io.writer import LogWriter, write_log

MEMS, REF = S.TOPIC_MEMS, S.TOPIC_REFERENCE
TIMES_REF = "times the rotation of the reference attitude"


def _problems(findings, severities=("fatal", "error")):
    return [f for f in findings if f.severity in severities]


def test_clean_log_has_no_errors_or_warnings(tmp_path):
    log = make_log(60.0, seed=20)
    path = tmp_path / "clean.mcap"
    write_log(path, log)
    report = analyze_file(path)
    assert _problems(report.findings, ("fatal", "error", "warning")) == []
    assert report.exit_code == 0
    rates = {c.topic: (c.measured_rate_hz, c.declared_rate_hz) for c in report.channels}
    assert rates[MEMS][1] == 200.0 and abs(rates[MEMS][0] - 200.0) < 1e-6
    assert abs(rates[S.TOPIC_GNSS][0] - 5.0) < 1e-6
    assert _problems(validate(log), ("fatal", "error", "warning")) == []
    # the optional channels missing are only information
    bare = make_log(20.0, seed=21, optional=False)
    infos = [f for f in validate(bare) if f.severity == "info"]
    assert {f.channel for f in infos} == {S.TOPIC_REFERENCE_IMU, S.TOPIC_GNSS}


def _drop(record, start, stop):
    keep = np.r_[0:start, stop:len(record)]
    return type(record)(**{k: None if v is None else v[keep] for k, v in vars(record).items()})


def _plant(name):
    """A log with one defect, and what the finding must say: (severity, channel, field,
    time, words in the message)."""
    log = make_log(60.0, seed=22)
    t = log.mems.time_s
    if name == "duplicated time":
        t[500] = t[499]
        return log, ("error", MEMS, "time_s", t[500], ["repeats", "sample 500"])
    if name == "backwards time":
        t[800] -= 0.02
        return log, ("error", MEMS, "time_s", t[800], ["backwards", "sample 800"])
    if name == "gap":
        gap_start = t[999]
        log.mems = _drop(log.mems, 1000, 1100)
        return log, ("warning", MEMS, "time_s", gap_start, ["1 gaps", "0.505 s at 5.000 s"])
    if name == "NaN":
        log.mems.dvel_m_s[1234, 1] = math.nan
        return log, ("error", MEMS, "dvel_m_s", t[1234], ["NaN", "sample 1234"])
    if name == "inf in reference":
        log.reference.height_m[321] = math.inf
        return log, ("error", REF, "height_m", log.reference.time_s[321], ["inf"])
    if name == "deg/s declared rad/s":  # found against the reference attitude
        log.mems.dtheta_rad *= 180 / math.pi
        return log, ("error", MEMS, "dtheta_rad", None, [TIMES_REF, "deg/s"])
    if name == "deg/s, reference not turning":  # found by the magnitude alone
        log.mems.dtheta_rad *= 180 / math.pi
        log.reference.quat_bn[:] = [1.0, 0.0, 0.0, 0.0]
        return log, ("error", MEMS, "dtheta_rad", None, ["99th percentile", "deg/s"])
    if name == "gyro scale off":
        log.mems.dtheta_rad *= 3.0
        return log, ("error", MEMS, "dtheta_rad", None, ["2.9", TIMES_REF + " (expected 1)"])
    if name == "accel in g":
        log.mems.dvel_m_s /= G
        return log, ("error", MEMS, "dvel_m_s", None, ["look like g"])
    if name == "rate off":
        log.metadata = make_metadata(mems_rate_hz=210.0)
        return log, ("error", MEMS, "time_s", None, ["200 Hz", "210 Hz", "4.8 %"])
    if name == "reference IMU in g":
        log.reference_imu.dvel_m_s /= G
        return log, ("error", S.TOPIC_REFERENCE_IMU, "dvel_m_s", None, ["g"])
    if name == "no overlap":
        log.reference.time_s += 1e5
        return log, ("fatal", REF, "time_s", log.reference.time_s[0], ["no overlap"])
    if name == "partial overlap":
        log.reference = piece(log.reference, 0, 3000)
        return log, ("warning", REF, "time_s", 29.99, ["covers only 50.0 %", "no reference after"])
    if name == "quaternion norm":
        log.reference.quat_bn[700] *= 1.01
        return log, ("error", REF, "quat_bn", log.reference.time_s[700], ["unit norm"])
    if name == "latitude in degrees":
        log.reference.lat_rad[:] = np.degrees(log.reference.lat_rad)
        return log, ("error", REF, "lat_rad", log.reference.time_s[0], ["degrees"])
    if name == "longitude out of range":
        log.gnss.lon_rad[40] = 4.0
        return log, ("error", S.TOPIC_GNSS, "lon_rad", log.gnss.time_s[40], ["+-pi"])
    if name == "counter jump":
        log.mems.counter[3000:] += 7
        return log, ("warning", MEMS, "counter", t[3000], ["7 samples missing"])
    if name == "missing reference":
        # GNSS fixes alone are a reference (docs/gnss.md); neither is fatal
        log.reference = ReferenceNav(*[np.empty((0, *s)) for s in ((), (), (), (), (3,), (4,))])
        log.gnss = None
        return log, ("fatal", REF, "", None, ["no reference to calibrate against", "missing"])
    if name == "only GNSS":
        log.reference = ReferenceNav(*[np.empty((0, *s)) for s in ((), (), (), (), (3,), (4,))])
        return log, ("info", REF, "", None, ["calibrated against /gnss/fix alone"])
    raise AssertionError(name)


DEFECTS = ["duplicated time", "backwards time", "gap", "NaN", "inf in reference",
           "deg/s declared rad/s", "deg/s, reference not turning", "gyro scale off",
           "accel in g", "rate off", "reference IMU in g", "no overlap", "partial overlap",
           "quaternion norm", "latitude in degrees", "longitude out of range", "counter jump",
           "missing reference", "only GNSS"]


@pytest.mark.parametrize("defect", DEFECTS)
def test_planted_defect_is_found_in_file_and_in_memory(tmp_path, defect):
    log, (severity, channel, field, time_s, words) = _plant(defect)
    path = tmp_path / "bad.mcap"
    write_log(path, log)
    for findings in (validate_file(path), analyze_log(log).findings):
        hits = [f for f in findings if (f.severity, f.channel, f.field) ==
                (severity, channel, field)]
        assert len(hits) == 1, (defect, [str(f) for f in findings])
        hit = hits[0]
        if time_s is not None:
            assert hit.time_s == pytest.approx(time_s), defect
            assert f"t={time_s:.3f} s" in hit.message or "no overlap" in hit.message
        assert hit.message.startswith(channel), hit.message
        if field:
            assert field in hit.message
        for word in words:
            assert word in hit.message, (word, hit.message)
        # nothing else is reported as an error (one defect, one error)
        others = [f for f in _problems(findings) if f is not hit]
        assert defect in ("backwards time",) or others == [], [str(f) for f in others]


def test_fatal_findings_stop_read_log_with_a_clear_message(tmp_path, caplog):
    log, _ = _plant("no overlap")
    path = tmp_path / "apart.mcap"
    write_log(path, log)
    assert len(read_log(path).reference) == len(log.reference)  # reading alone works
    with pytest.raises(LogFormatError, match=r"apart.mcap: unusable calibration log: "
                                             r"/reference/nav time_s: no overlap"):
        read_validated(path)
    log, _ = _plant("NaN")
    write_log(path, log)
    with caplog.at_level("WARNING", logger="memscal.io"):
        read_validated(path)  # errors do not stop reading: they are logged
    assert "dvel_m_s" in caplog.text and "NaN" in caplog.text


def test_missing_reference_channel_in_a_file(tmp_path):
    log = make_log(20.0, seed=23)
    path = tmp_path / "mems_only.mcap"
    with LogWriter(path, log.metadata) as w:
        w.write_mems(log.mems)
    with pytest.raises(LogFormatError, match=r"mems_only.mcap: no samples on /reference/nav "
                                             r"nor on /gnss/fix"):
        read_log(path)
    report = analyze_file(path)
    assert report.exit_code == 2
    assert any(f.severity == "fatal" and f.channel == REF for f in report.findings)


def test_file_level_problems_are_findings(tmp_path):
    log = make_log(30.0, seed=24)
    path = tmp_path / "ok.mcap"
    write_log(path, log, chunk_bytes=64 * 1024)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    report = analyze_file(cut)
    assert report.complete is False and report.exit_code == 0
    assert any(f.severity == "warning" and "no MCAP summary/footer" in f.message
               for f in report.findings)
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    fatal = analyze_file(tmp_path / "junk.mcap").findings
    assert [f.severity for f in fatal] == ["fatal"] and "junk.mcap" in fatal[0].message
    wrong = tmp_path / "wrong.mcap"
    with LogWriter(wrong, log.metadata) as w:
        sid = w._mcap.register_schema("sensor_msgs/msg/Imu", "ros2msg", b"float64 x\n")
        cid = w._mcap.register_channel(MEMS, "cdr", sid)
        w._mcap.add_message(cid, 0, b"\x00\x01\x00\x00" + bytes(8), 0)
        w.write_reference(log.reference)
    findings = validate_file(wrong)
    assert any(f.severity == "fatal" and f.channel == MEMS and "sensor_msgs/msg/Imu"
               in f.message for f in findings)


def test_metadata_defects(tmp_path):
    log = make_log(20.0, seed=25)
    log.metadata = make_metadata(body_frame="ENU", time_base="utc", stationary_end_s=500.0)
    findings = validate(log)
    by_field = {f.field: f for f in findings if f.channel == ""}
    assert by_field["body_frame"].severity == "error" and "'ENU'" in by_field["body_frame"].message
    assert by_field["time_base"].severity == "warning"
    assert by_field["stationary_end_s"].severity == "warning"
