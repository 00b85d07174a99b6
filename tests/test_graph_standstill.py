"""Standstill in the smoother: detection from the reference, and what the factors add."""

import numpy as np
import pytest

from conftest import cached_simulation
from memscal.graph import SmootherConfig, calibrate
from memscal.graph.problem import at_rest
from memscal.io.records import ReferenceNav
from memscal.nav import transform

DEG_H = np.pi / 180 / 3600
#: as tests/test_graph.py: 2 minutes standing, 10 minutes of driving with stops
SHORT = ("gkv10-bench", 3, 600.0, (0.0, 0.0, 0.0), 120.0)


def _reference(speed_m_s: float, yaw_rate_rad_s: float, duration_s: float = 30.0):
    t = np.arange(0.0, duration_s, 0.01)
    n = t.size
    yaw = yaw_rate_rad_s * t
    quat = np.stack([transform.dcm_to_quat(transform.euler_to_dcm(0.0, 0.0, y)) for y in yaw])
    vel = np.zeros((n, 3))
    vel[:, 0] = speed_m_s
    return ReferenceNav(t, np.full(n, 1.0), np.full(n, 0.5), np.full(n, 50.0), vel, quat)


@pytest.mark.parametrize(("speed", "yaw_rate", "expected"), [
    (0.0, 0.0, True),          # standing
    (0.1, 0.0, False),         # creeping at 10 cm/s
    (0.0, 0.01, False),        # turning on the spot (a turntable, not a car): 0.04 rad in 4 s
    (0.0, 2e-5, True),         # sway-sized attitude change: 8e-5 rad in 4 s
])
def test_rest_needs_low_speed_and_no_turn(speed, yaw_rate, expected):
    ref = _reference(speed, yaw_rate)
    times = np.arange(0.0, 30.0, 1.0)
    rest = at_rest(ref, times, 0.05, 2.0, 1e-3)
    inside = (times >= 2.0) & (times <= ref.time_s[-1] - 2.0)
    assert np.all(rest[inside] == expected)
    # keyframes whose +-2 s window the reference does not cover are never at rest
    assert not np.any(rest[~inside])


@pytest.fixture(scope="module")
def short_drive():
    return cached_simulation(*SHORT)


def test_the_stops_of_a_drive_are_found(short_drive):
    """Against the simulator's own stop list: nothing found at rest while the car moves,
    and the inside of every stop (beyond the 2 s margin and the reference speed noise)
    found."""
    log = short_drive.log
    times = np.arange(log.reference.time_s[0] + 1.0, log.reference.time_s[-1] - 1.0, 1.0)
    rest = at_rest(log.reference, times, 0.05, 2.0, 1e-3)
    stops = short_drive.drive.stops
    in_stop = np.zeros(times.size, bool)
    deep = np.zeros(times.size, bool)
    for a, b in stops:
        in_stop |= (times >= a) & (times <= b)
        deep |= (times >= a + 3.0) & (times <= b - 3.0)
    assert len(stops) >= 3
    assert not np.any(rest & ~in_stop)
    assert rest[deep].mean() > 0.95


def test_standstill_determines_the_reference_gyro_bias(short_drive):
    """Gyrocompassing at rest: the reference IMU's z gyro meets the vertical Earth rate
    directly, so its bias (prior 0.01 deg/h) is determined better than by the drive alone,
    and the MEMS z-gyro bias, which inherits it, too. Both stay consistent with truth."""
    log = short_drive.log
    with_ss = calibrate(log, SmootherConfig(use_standstill=True))
    without = calibrate(log, SmootherConfig(use_standstill=False))
    rep = with_ss.report["standstill"]
    assert rep["used"] and rep["stretches"] >= 3
    # the stretches lie inside the simulator's stops
    for a, b in rep["stretches_s"]:
        assert any(s0 <= a <= b <= s1 for s0, s1 in short_drive.drive.stops)
    assert rep["seconds"] > 100.0
    assert without.report["standstill"]["keyframes"] == 0
    rb_with = np.array(with_ss.report["reference_imu_bias"]["sigma"])
    rb_without = np.array(without.report["reference_imu_bias"]["sigma"])
    assert rb_with[5] < 0.9 * rb_without[5]           # z gyro, rad/s: measured 0.855
    assert with_ss.sigma[2] < without.sigma[2]
    # the standstill factors fit (the simulated car stands exactly still, so their
    # whitened residuals are far below 1), and the estimate agrees with truth
    chi2 = with_ss.report["residuals"]["standstill"]["chi2_per_dim"]
    assert chi2 < 0.5
    truth_bg = short_drive.truth.gyro.bias
    assert np.all(np.abs(with_ss.calibration[:3] - truth_bg) < 3.5 * with_ss.sigma[:3])


def _rotate_at_rest(log, axis: int, amplitude_rad: float, t0: float, t1: float):
    """A copy of the log in which the standing car turns about its body ``axis`` by
    ``amplitude_rad`` (smoothly from t0 to t1 s): both IMUs and the reference attitude see
    the rotation; the reference position and velocity do not change."""
    import copy

    def delta(t):
        s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        d = np.zeros((t.size, 3))
        d[:, axis] = amplitude_rad * s * s * (3.0 - 2.0 * s)          # smoothstep
        return d

    def rotate_imu(imu):
        imu = copy.copy(imu)
        t = imu.time_s
        dt = np.diff(np.concatenate([[t[0] - (t[1] - t[0])], t]))
        d, d_prev = delta(t), delta(t - dt)
        w, f = imu.dtheta_rad / dt[:, None], imu.dvel_m_s / dt[:, None]
        # in the turned axes: w' = Exp(d)^T w + d_dot, f' = Exp(d)^T f (first order in d)
        imu.dtheta_rad = imu.dtheta_rad - np.cross(d, w) * dt[:, None] + (d - d_prev)
        imu.dvel_m_s = imu.dvel_m_s - np.cross(d, f) * dt[:, None]
        return imu

    out = copy.copy(log)
    out.mems, out.reference_imu = rotate_imu(log.mems), rotate_imu(log.reference_imu)
    ref = copy.copy(log.reference)
    ref.quat_bn = transform.quat_mult(ref.quat_bn, transform.quat_from_rotvec(delta(ref.time_s)))
    out.reference = ref
    return out


@pytest.fixture(scope="module")
def results_at_rest(short_drive):
    """Calibrations with and without standstill of the log, and of the log in which the
    car leans by 0.1 mrad about x during the standing start (a passenger shifting)."""
    leaned = _rotate_at_rest(short_drive.log, 0, 1e-4, 20.0, 80.0)
    return {(name, use): calibrate(log, SmootherConfig(use_standstill=use))
            for name, log in (("still", short_drive.log), ("leaned", leaned))
            for use in (True, False)}


def test_a_lean_while_standing_does_not_move_the_gyro_biases(results_at_rest):
    """Tilt is left nearly free by the standstill model: a 0.1 mrad lean within a minute
    (1e-5 rad in 4 s, which the rest detection accepts) moved the x-gyro bias by 0.006 deg/h
    (0.2 sigma) with a 2e-5 rad tilt anchor; with the tilt free it moves it by < 0.02 sigma."""
    r = results_at_rest
    for use in (True, False):
        moved = np.abs(r["leaned", use].calibration[:3] - r["still", use].calibration[:3])
        assert np.all(moved < 0.02 * r["still", use].sigma[:3])
    ss = r["leaned", True].report["standstill"]
    assert any(a < 20.0 and b > 80.0 for a, b in ss["stretches_s"])    # not cut out
    assert ss["inconsistent_stretches"] == []
    assert max(s["chi2_per_dim"] for s in
               r["still", True].report["standstill"]["stretch_detail"]) < 0.5


def test_a_turn_while_standing_is_cut_out(short_drive, results_at_rest):
    """A 0.6 mrad turn about the vertical within a minute of the standing start: the
    reference IMU sees it (up to 6e-5 rad in 4 s against the 2e-5 rad check), so the
    stretch is split around it instead of forcing the turn into the z-gyro bias (which it
    moved by 0.42 deg/h, 14 sigma, without the check)."""
    turned = _rotate_at_rest(short_drive.log, 2, 6e-4, 20.0, 80.0)
    res = calibrate(turned, SmootherConfig(use_standstill=True))
    stretches = res.report["standstill"]["stretches_s"]
    assert not any(a < 50.0 < b for a, b in stretches)
    assert any(b < 30.0 for a, b in stretches) and any(70.0 < a < 118.0 for a, b in stretches)
    still = results_at_rest["still", True]
    assert abs(res.calibration[2] - still.calibration[2]) < 0.1 * still.sigma[2]


def test_without_the_rotation_check_a_turn_at_rest_is_flagged(short_drive):
    """With the reference-IMU check off, a 1.5 mrad turn within a minute (1.5e-4 rad in
    4 s, under the attitude test's 1e-3 rad) enters the standstill model, and the stretch's
    residuals report it as inconsistent."""
    turned = _rotate_at_rest(short_drive.log, 2, 1.5e-3, 20.0, 80.0)
    cfg = SmootherConfig(use_standstill=True, standstill_max_rotation_rad=np.inf)
    bad = calibrate(turned, cfg).report["standstill"]["inconsistent_stretches"]
    assert len(bad) == 1 and bad[0][0] < 20.0 and bad[0][1] > 80.0
