"""The independent simulation mode (memscal.sim.independent): separate clocks, mounting,
lever arm and reference error processes, checked against computations it does not share."""

import copy
import functools

import numpy as np
import pytest

from conftest import with_truth_reference
from memscal.nav import error_model, transform
from memscal.nav.free_inertial import free_inertial
from memscal.sim import imu
from memscal.sim.independent import (
    ErrorComponent,
    IndependentConfig,
    ReferenceErrors,
    StreamTiming,
    simulate_independent,
)

ARM = (0.8, -0.4, -0.3)
FLIP = (180.0, -7.0, 185.0)        # upside down and backwards, plus a few degrees


@functools.lru_cache(maxsize=4)
def _sim(profile="ideal", seed=1, driving_s=600.0, **kw):
    cfg = IndependentConfig(profile=profile, seed=seed, driving_s=driving_s, stationary_s=60.0,
                            **dict(kw))
    return simulate_independent(cfg)


def _in_a_turn(result, rate=0.25):
    """A time (s) where the car turns at >= rate rad/s."""
    tr = result.trajectory
    yaw = np.unwrap(transform.quat_to_euler(tr.quat_bn)[:, 2])
    r = np.gradient(yaw, tr.time_s)
    k = np.flatnonzero(np.abs(r) > rate)
    assert k.size, "the drive has no turn that fast"
    return float(tr.time_s[k[0]]), float(np.abs(r[k[0]]))


def test_ideal_unit_started_in_a_turn_at_a_lever_arm_navigates_within_1_m():
    """The MEMS sits 0.9 m from the reference, mounted upside down and backwards with a few
    degrees more, on its own 200 Hz oscillator (40 ppm fast, 1.3 ms out of phase); the
    free-inertial run starts in a turn. The sensor's start velocity differs from the
    reference point's by omega x l (~0.25 m/s); without it the ideal unit was 111 m off
    after 540 s (0.38 m with it)."""
    res = _sim(mems=StreamTiming(200.0, phase_s=1.3e-3, rate_error_ppm=40.0),
               mounting_rpy_deg=FLIP, lever_arm_m=ARM, driving_s=660.0)
    log = with_truth_reference(res)
    t0, rate = _in_a_turn(res)
    assert rate > 0.25
    fi = free_inertial(log, None, start_s=t0, end_s=t0 + 600.0)
    assert fi.time_s[-1] - fi.start_s == pytest.approx(600.0, abs=0.01)
    assert fi.max_ds_m < 1.0


def test_mems_increments_are_the_sensors_own_in_its_axes():
    """The measured increments of the ideal unit equal the reference body's increments at
    the lever arm point rotated by the mounting, on the MEMS's own sample intervals
    (computed here directly from the kinematics)."""
    timing = StreamTiming(100.0, phase_s=2.5e-3, rate_error_ppm=-25.0)
    res = _sim(mems=timing, mounting_rpy_deg=FLIP, lever_arm_m=ARM)
    starts = timing.sample_starts(res.drive.duration_s)
    grid = np.concatenate([[0.0], starts])
    cfg = res.log.metadata.extra["simulation"]
    traj, nodes = imu.true_trajectory(res.drive.kinematics, grid, np.deg2rad(cfg["lat0_deg"]),
                                      np.deg2rad(cfg["lon0_deg"]), cfg["height0_m"])
    inc = imu.true_increments(res.drive.kinematics, traj, nodes, np.asarray(ARM))
    c = transform.euler_to_dcm(*np.deg2rad(FLIP))
    expect = (c.T @ inc.dtheta_rad[1:].T).T
    assert res.log.mems.time_s == pytest.approx(starts[1:], abs=1e-12)
    assert np.abs(res.log.mems.dtheta_rad - expect).max() < 1e-15
    assert res.log.metadata.mounting_rpy_rad == pytest.approx(np.deg2rad(FLIP))


def test_stamps_jitter_and_delay_and_the_offset_is_declared_or_not():
    timing = StreamTiming(200.0, jitter_s=0.5e-3, stamp_delay_s=0.02)
    res = _sim(mems=timing)
    true_t = timing.sample_starts(res.drive.duration_s)[1:]
    d = res.log.mems.time_s - true_t
    assert np.mean(d) == pytest.approx(0.02, abs=3e-5)
    assert np.std(d) == pytest.approx(0.5e-3, rel=0.05)
    assert np.all(np.diff(res.log.mems.time_s) > 0)
    assert res.log.metadata.mems_time_offset_s == pytest.approx(-0.02)
    assert np.array_equal(res.log.mems.counter, np.arange(1, true_t.size + 1))
    hidden = _sim(mems=timing, declare_mems_offset=False)
    assert hidden.log.metadata.mems_time_offset_s is None


def test_reference_error_processes_have_their_statistics():
    """Gauss-Markov of tau 60 s: x(k+1) - exp(-dt/tau) x(k) is white with variance
    sigma^2 (1 - exp(-2 dt/tau)); white: no correlation from one sample to the next; the
    log reports sigmas 0.3x the true ones."""
    errs = ReferenceErrors(
        position=(ErrorComponent("white", (0.05, 0.05, 0.1)),),
        velocity=(ErrorComponent("gauss_markov", (0.02, 0.02, 0.02), 60.0),),
        attitude=(ErrorComponent("white", (1e-4, 1e-4, 1e-4)),), reported_scale=0.3)
    res = _sim(reference_errors=errs, seed=7)
    tr, ref = res.trajectory, res.log.reference
    dv = ref.vel_ned_m_s - tr.vel_ned_m_s
    phi = np.exp(-0.01 / 60.0)
    w = dv[1:] - phi * dv[:-1]
    assert np.var(w) / (0.02**2 * (1.0 - phi**2)) == pytest.approx(1.0, abs=0.03)
    assert abs(np.corrcoef(w[:-1].ravel(), w[1:].ravel())[0, 1]) < 0.02
    n = transform.dcm_ecef_to_ned(tr.lat_rad[0], tr.lon_rad[0])[0]
    dp = (transform.geodetic_to_ecef(ref.lat_rad, ref.lon_rad, ref.height_m)
          - transform.geodetic_to_ecef(tr.lat_rad, tr.lon_rad, tr.height_m)) @ n
    assert abs(np.corrcoef(dp[:-1], dp[1:])[0, 1]) < 0.02
    assert np.std(dp) == pytest.approx(0.05, rel=0.05)
    assert ref.vel_sigma_m_s[0] == pytest.approx(0.3 * np.array([0.02] * 3))


def test_outages_and_dropouts_remove_samples():
    res = _sim(reference_outages=((300.0, 30.0),), mems_dropouts=((200.0, 0.5),))
    t = res.log.reference.time_s
    assert not np.any((t > 300.0) & (t <= 330.0))
    assert np.max(np.diff(t)) == pytest.approx(30.01, abs=1e-6)
    m = res.log.mems
    assert np.max(np.diff(m.time_s)) == pytest.approx(0.505, abs=1e-6)
    assert np.max(np.diff(m.counter.astype(np.int64))) == 101


def test_undeclared_mounting_gives_the_coefficients_of_the_declared_axes():
    """With the log declaring the mounting 0.5 deg off, the truth in the declared axes is
    (I + K) R - I: removing it from the data leaves the declared axes' true increments."""
    true_m, dec_m = (0.0, 0.0, 90.0), (0.3, -0.2, 90.4)
    res = _sim(profile="gkv10-bench", mounting_rpy_deg=true_m, declared_mounting_rpy_deg=dec_m)
    log = res.log
    clean = copy.deepcopy(res.truth)
    clean.gyro.gauss_markov = clean.accel.gauss_markov = None
    corr = error_model.correct_increments(log.mems, clean, 1.0 / log.metadata.mems_rate_hz)
    grid = StreamTiming(200.0).sample_starts(res.drive.duration_s)     # starts at 0
    cfg = log.metadata.extra["simulation"]
    traj, nodes = imu.true_trajectory(res.drive.kinematics, grid, np.deg2rad(cfg["lat0_deg"]),
                                      np.deg2rad(cfg["lon0_deg"]), cfg["height0_m"])
    inc = imu.true_increments(res.drive.kinematics, traj, nodes, None)
    c_dec = transform.euler_to_dcm(*np.deg2rad(dec_m))
    expect = inc.dtheta_rad @ c_dec
    assert expect.shape == corr.dtheta_rad.shape
    # what remains is the drift and white noise (0.01 deg/sqrt(h) over 5 ms: 2e-7 rad)
    resid = corr.dtheta_rad - expect
    assert np.std(resid) < 1e-6
    assert np.abs(res.truth.gyro.matrix[0, 1]) > 3e-3          # the 0.4 deg are in K
