"""i2Nav (KF-GINS/OB_GINS) and generic CSV imports: a simulated log exported to each format
and imported back through `memscal import` matches the original within the format's
precision; bad input is a clear error naming the file and line."""

import math

import numpy as np
import pytest

from conftest import cached_simulation
from memscal.cli.main import main
from memscal.importers.csv_import import (
    G0,
    GNSS_FIELDS,
    MEMS_FIELDS,
    CsvUnits,
    export_csv,
    parse_mapping,
    read_mems_gnss_csv,
)
from memscal.importers.i2nav import export_i2nav
from memscal.io.reader import read_log
from memscal.units import DEG


@pytest.fixture(scope="module")
def drive():
    return cached_simulation("gkv10-bench", 2, driving_s=120.0, stationary_s=10.0).log


def _same_rotation(q1, q2, tol):
    # q and -q are one rotation: compare |q1 . q2| with 1
    dot = np.abs(np.sum(q1 * q2, axis=1))
    assert np.max(1.0 - dot) < tol


def _check(log, orig, text_precision=0.0):
    np.testing.assert_array_equal(log.mems.time_s, orig.mems.time_s)
    np.testing.assert_allclose(log.mems.dtheta_rad, orig.mems.dtheta_rad, rtol=0,
                               atol=text_precision)
    np.testing.assert_allclose(log.mems.dvel_m_s, orig.mems.dvel_m_s, rtol=0,
                               atol=text_precision)
    r, o = log.reference, orig.reference
    np.testing.assert_array_equal(r.time_s, o.time_s)
    # deg <-> rad in float64: a few ulp of 1 rad
    np.testing.assert_allclose(r.lat_rad, o.lat_rad, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.lon_rad, o.lon_rad, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(r.height_m, o.height_m)
    np.testing.assert_array_equal(r.vel_ned_m_s, o.vel_ned_m_s)
    _same_rotation(r.quat_bn, o.quat_bn, 1e-14)  # through Euler angles in degrees


def test_i2nav_round_trip(tmp_path, drive, capsys):
    imu, nav, gnss = tmp_path / "imu.txt", tmp_path / "truth.nav", tmp_path / "gnss.pos"
    export_i2nav(drive, imu, nav, gnss, gps_week=2300)
    out = tmp_path / "i2nav.mcap"
    code = main(["import", "i2nav", str(imu), str(nav), str(gnss), "--out", str(out),
                 "--unit-serial", "X1", "--imu-model", "GKV-10", "--mems-rate-hz", "200"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "result     usable" in text
    log = read_log(out)
    _check(log, drive)
    assert log.metadata.time_base == "gps" and log.metadata.extra["gps_week"] == 2300
    assert log.metadata.reference_rate_hz == 100.0     # measured from the .nav times
    np.testing.assert_allclose(log.gnss.lat_rad, drive.gnss.lat_rad, rtol=0, atol=1e-15)


def test_i2nav_gnss_alone(tmp_path, drive, capsys):
    """IMU text and a GNSS .pos file, no .nav: a log calibrated against the GNSS."""
    imu, nav, gnss = tmp_path / "imu.txt", tmp_path / "truth.nav", tmp_path / "gnss.pos"
    export_i2nav(drive, imu, nav, gnss, gps_week=2300)
    out = tmp_path / "gnss.mcap"
    code = main(["import", "i2nav", str(imu), "--gnss", str(gnss), "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "reference  gnss" in text and "calibrated against /gnss/fix alone" in text
    log = read_log(out)
    assert log.reference is None and len(log.gnss) == len(drive.gnss)
    np.testing.assert_allclose(log.gnss.height_m, drive.gnss.height_m, rtol=0, atol=1e-9)
    # both given: the .nav is the reference, the fixes ride along
    both = tmp_path / "both.mcap"
    assert main(["import", "i2nav", str(imu), "--nav", str(nav), "--gnss", str(gnss),
                 "--out", str(both), "--quiet"]) == 0
    assert read_log(both).reference is not None
    assert main(["import", "i2nav", str(imu), "--out", str(both), "--quiet"]) == 2
    assert "needs something to calibrate against" in capsys.readouterr().err


def test_i2nav_binary_imu(tmp_path, drive):
    imu, nav = tmp_path / "imu.bin", tmp_path / "truth.nav"
    export_i2nav(drive, imu, nav)
    assert imu.stat().st_size == len(drive.mems) * 7 * 8
    out = tmp_path / "bin.mcap"
    assert main(["import", "i2nav", str(imu), str(nav), "--out", str(out), "--quiet"]) == 0
    _check(read_log(out), drive)
    with open(imu, "ab") as f:
        f.write(b"\0" * 8)
    assert main(["import", "i2nav", str(imu), str(nav), "--out", str(out), "--quiet"]) == 2


def test_i2nav_odometer_column_and_kf_gins_layout(tmp_path):
    # lines as in the KF-GINS sample data: 8 columns with the odometer last
    imu = tmp_path / "imu.txt"
    rows = []
    for k in range(400):
        t = 357000.0 + k * 0.005
        rows.append(f"{t:.6f} {1e-6:.9e} {-2e-6:.9e} {3e-5 * math.sin(k / 50):.9e} "
                    f"{1e-4:.9e} {-2e-4:.9e} {-0.04903:.9e} {0.05 * k:.4f}")
    imu.write_text("\n".join(rows) + "\n")
    nav = tmp_path / "truth.nav"
    nav.write_text("\n".join(
        f"2300 {357000.0 + k * 0.01:.6f} 30.4447873701 114.4718632047 20.899 0 0 0 0.85 -2.0 185.7"
        for k in range(200)) + "\n")
    out = tmp_path / "o.mcap"
    assert main(["import", "i2nav", str(imu), str(nav), "--out", str(out), "--quiet"]) in (0, 1)
    log = read_log(out)
    assert len(log.mems) == 400 and log.mems.dtheta_rad[0, 1] == -2e-6
    assert log.metadata.mems_rate_hz == 200.0
    assert math.degrees(log.reference.lat_rad[0]) == pytest.approx(30.4447873701, abs=1e-12)


def test_i2nav_bad_line_names_file_and_line(tmp_path, capsys):
    imu = tmp_path / "imu.txt"
    imu.write_text("1.0 0 0 0 0 0 0\n1.005 0 0 0 0 0\n")
    nav = tmp_path / "t.nav"
    nav.write_text("0 1.0 30 114 20 0 0 0 0 0 0\n")
    assert main(["import", "i2nav", str(imu), str(nav), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"{imu}, line 2: 6 columns" in err
    imu.write_text("1.0 0 0 0 0 0 0\n1.005 0 0 nan? 0 0 0\n")
    assert main(["import", "i2nav", str(imu), str(nav), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "line 2, column 4: 'nan?' is not a number" in capsys.readouterr().err


def test_csv_round_trip(tmp_path, drive):
    mems, ref = tmp_path / "mems.csv", tmp_path / "ref.csv"
    export_csv(drive, mems, ref)
    out = tmp_path / "csv.mcap"
    assert main(["import", "csv", str(mems), str(ref), "--out", str(out), "--quiet",
                 "--gyro-unit", "rad", "--accel-unit", "m/s", "--mems-rate-hz", "200"]) == 0
    _check(read_log(out), drive)


def test_csv_mapping_units_and_axes(tmp_path, drive):
    """Rates in deg/s and g, time in ms, FLU axes, own column names: converted back to the
    log's increments (rad, m/s), FRD, s."""
    m = drive.mems
    n = 2000
    t, dth, dv = m.time_s[:n], m.dtheta_rad[:n], m.dvel_m_s[:n]
    dt = np.diff(t, prepend=t[0] - 0.005)
    rate_dps = np.degrees(dth / dt[:, None]) * [1, -1, -1]    # FRD -> FLU
    acc_g = dv / dt[:, None] / G0 * [1, -1, -1]
    path = tmp_path / "dev.csv"
    with open(path, "w") as f:
        f.write("stamp_ms;wx;wy;wz;fx;fy;fz;temp\n".replace(";", ","))
        for k in range(n):
            values = [t[k] * 1e3, *rate_dps[k], *acc_g[k], 21.5]
            f.write(",".join(repr(float(v)) for v in values) + "\n")
    ref = tmp_path / "ref.csv"
    export_csv(drive, tmp_path / "unused.csv", ref)
    out = tmp_path / "mapped.mcap"
    code = main(["import", "csv", str(path), str(ref), "--out", str(out), "--quiet",
                 "--mems-columns", "time=stamp_ms,gx=wx,gy=wy,gz=wz,ax=fx,ay=fy,az=fz,"
                 "temperature=temp", "--time-unit", "ms", "--gyro-unit", "deg/s",
                 "--accel-unit", "g", "--mems-axes", "x,-y,-z", "--mems-rate-hz", "200"])
    assert code in (0, 1)   # only 10 s of MEMS against a longer reference: warnings/errors ok
    log = read_log(out)
    np.testing.assert_allclose(log.mems.time_s, t, rtol=1e-15, atol=0)
    # rate * dt with dt from ms-scaled times: float64 rounding, relative ~1e-12
    np.testing.assert_allclose(log.mems.dtheta_rad, dth, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(log.mems.dvel_m_s, dv, rtol=1e-9, atol=1e-15)
    assert np.all(log.mems.temperature_c == 21.5)


def test_csv_missing_column_is_named(tmp_path, drive, capsys):
    mems, ref = tmp_path / "mems.csv", tmp_path / "ref.csv"
    export_csv(drive, mems, ref)
    assert main(["import", "csv", str(mems), str(ref), "--out", str(tmp_path / "x.mcap"),
                 "--mems-columns", "gx=omega_x", "--gyro-unit", "rad",
                 "--accel-unit", "m/s"]) == 2
    err = capsys.readouterr().err
    assert "no column 'omega_x' for field 'gx'" in err and str(mems) in err
    assert main(["import", "csv", str(mems), str(ref), "--out", str(tmp_path / "x.mcap"),
                 "--gyro-unit", "rad/s", "--accel-unit", "m/s"]) == 2
    assert "both must be rates" in capsys.readouterr().err


_HEADER = "time,gx,gy,gz,ax,ay,az"


def _gnss_csv(path, header, rows):
    """A MEMS CSV (increments) with extra columns: rows of (time, extra text)."""
    with open(path, "w") as f:
        f.write(header + "\n")
        for t, extra in rows:
            f.write(f"{t!r},1e-5,0,0,0,0,-0.049,{extra}\n")


def test_csv_gnss_columns_make_a_gnss_only_log(tmp_path, drive, capsys):
    """MEMS increments and GNSS fixes in one table, no reference table: a log calibrated
    against the GNSS alone; empty GNSS fields on the rows between fixes."""
    m, g = drive.mems, drive.gnss
    row = np.searchsorted(m.time_s, g.time_s)
    on_row = (row < len(m)) & (m.time_s[np.minimum(row, len(m) - 1)] == g.time_s)
    assert on_row.sum() == len(g) - 1              # the fix at t = 0 is before the MEMS
    fix_at = dict(zip(row[on_row].tolist(), np.flatnonzero(on_row).tolist(), strict=True))
    path = tmp_path / "mems_gnss.csv"
    with open(path, "w") as f:
        f.write(",".join(MEMS_FIELDS + GNSS_FIELDS) + "\n")
        for k in range(len(m)):
            values = [m.time_s[k], *m.dtheta_rad[k], *m.dvel_m_s[k]]
            j = fix_at.get(k)
            gnss = [""] * 12 if j is None else [repr(float(x)) for x in (
                g.lat_rad[j] / DEG, g.lon_rad[j] / DEG, g.height_m[j], *g.pos_sigma_m[j],
                *g.vel_ned_m_s[j], *g.vel_sigma_m_s[j])]
            f.write(",".join([*(repr(float(v)) for v in values), *gnss]) + "\n")
    out = tmp_path / "gnss.mcap"
    code = main(["import", "csv", str(path), "--out", str(out), "--gyro-unit", "rad",
                 "--accel-unit", "m/s", "--mems-rate-hz", "200"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "reference  gnss" in text
    log = read_log(out)
    assert log.reference is None
    np.testing.assert_array_equal(log.mems.dtheta_rad, m.dtheta_rad)
    got, sel = log.gnss, np.flatnonzero(on_row)
    np.testing.assert_array_equal(got.time_s, g.time_s[sel])
    np.testing.assert_allclose(got.lat_rad, g.lat_rad[sel], rtol=0, atol=1e-15)  # via deg
    np.testing.assert_allclose(got.lon_rad, g.lon_rad[sel], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(got.height_m, g.height_m[sel])
    np.testing.assert_array_equal(got.pos_sigma_m, g.pos_sigma_m[sel])   # up stored as down
    np.testing.assert_array_equal(got.vel_ned_m_s, g.vel_ned_m_s[sel])
    np.testing.assert_array_equal(got.vel_sigma_m_s, g.vel_sigma_m_s[sel])
    assert log.metadata.gnss_rate_hz == 5.0


def test_csv_gnss_mapping_units_and_missing_velocity(tmp_path):
    """Own column names, lat/lon in rad, NED velocity as given (north 4, east 3, down -0.5
    m/s), a fix without velocity (NaN, and then no velocity sigmas); no sigma columns."""
    path = tmp_path / "m.csv"
    lat, lon = math.radians(55.75), math.radians(37.6)
    _gnss_csv(path, _HEADER + ",lat_rad,lon_rad,h,vn,ve,vd,svn,sve,svd", [
        (0.005, f"{lat!r},{lon!r},150.5,4,3,-0.5,0.1,0.2,0.3"), (0.010, ",,,,,,,,"),
        (0.015, f"{lat!r},{lon!r},151.0,,,,,,"), (0.020, ",,,,,,,,")])
    mapping = parse_mapping("gnss_lat=lat_rad,gnss_lon=lon_rad,gnss_height=h,gnss_vn=vn,"
                            "gnss_ve=ve,gnss_vd=vd,gnss_sd_vn=svn,gnss_sd_ve=sve,gnss_sd_vd=svd")
    mems, g = read_mems_gnss_csv(path, mapping, CsvUnits(gyro="rad", accel="m/s",
                                                         angle="rad"))
    assert len(mems) == 4 and len(g) == 2
    np.testing.assert_array_equal(g.time_s, [0.005, 0.015])
    np.testing.assert_array_equal(g.lat_rad, [lat, lat])
    np.testing.assert_array_equal(g.height_m, [150.5, 151.0])
    np.testing.assert_array_equal(g.vel_ned_m_s[0], [4.0, 3.0, -0.5])
    assert np.all(np.isnan(g.vel_ned_m_s[1]))
    assert g.pos_sigma_m is None and g.vel_sigma_m_s is None
    # MEMS columns alone: no GNSS
    plain = tmp_path / "plain.csv"
    _gnss_csv(plain, _HEADER + ",temperature", [(0.005, "20"), (0.010, "20")])
    assert read_mems_gnss_csv(plain, None, CsvUnits(gyro="rad", accel="m/s"))[1] is None


@pytest.mark.parametrize("header,rows,message", [
    # not a number: file, line and column
    (",gnss_lat,gnss_lon,gnss_height", [(0.005, "55.7,37.6,150"), (0.01, "55.7,abc,150")],
     "line 3, column 'gnss_lon': 'abc' is not a number"),
    # a set's column missing
    (",gnss_lat,gnss_lon,gnss_height,gnss_vn,gnss_ve", [(0.005, "55.7,37.6,150,1,2")],
     "no column 'gnss_vd' for field 'gnss_vd': the fields gnss_vn, gnss_ve, gnss_vd go "
     "together"),
    (",gnss_lat,gnss_lon", [(0.005, "55.7,37.6")], "no column 'gnss_height'"),
    (",gnss_vn,gnss_ve,gnss_vd", [(0.005, "1,2,3")], "GNSS columns without the position"),
    # a row with part of a set
    (",gnss_lat,gnss_lon,gnss_height", [(0.005, "55.7,37.6,150"), (0.01, "55.7,,150")],
     "line 3, column 'gnss_lon': empty where the other fields of its set have values"),
    (",gnss_lat,gnss_lon,gnss_height,gnss_sd_n,gnss_sd_e,gnss_sd_u",
     [(0.005, "55.7,37.6,150,,,")], "line 2, column 'gnss_sd_n': empty on a GNSS fix"),
    (",gnss_lat,gnss_lon,gnss_height,gnss_vn,gnss_ve,gnss_vd",
     [(0.005, "55.7,37.6,150,,,"), (0.01, ",,,1,2,3")],
     "line 3, column 'gnss_vn': a GNSS value on a row without a fix"),
    # an empty MEMS field
    (",gnss_lat,gnss_lon,gnss_height", [(0.005, ",,"), ("", "55.7,37.6,150")],
     "line 3, column 'time': no value"),
    # no GNSS and no reference table
    (",temperature", [(0.005, "20"), (0.01, "20")], "needs something to calibrate against"),
])
def test_csv_bad_gnss_columns_are_clear_errors(tmp_path, capsys, header, rows, message):
    path = tmp_path / "bad.csv"
    with open(path, "w") as f:
        f.write(_HEADER + header + "\n")
        for t, extra in rows:
            f.write(f"{t},1e-5,0,0,0,0,-0.049,{extra}\n")
    assert main(["import", "csv", str(path), "--out", str(tmp_path / "x.mcap"),
                 "--gyro-unit", "rad", "--accel-unit", "m/s"]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err and "Traceback" not in err, err
