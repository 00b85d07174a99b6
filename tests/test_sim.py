"""The drive simulator: timeline, realism of the motion, truth, and agreement with the
mechanization (the ideal unit navigates freely for an hour within metres of the truth)."""

import numpy as np
import pytest

from conftest import cached_simulation, with_truth_reference
from memscal.nav import transform
from memscal.nav.free_inertial import free_inertial
from memscal.sim import profiles


def test_ideal_unit_navigates_one_hour_within_5_m(ideal_drive):
    log = with_truth_reference(ideal_drive)
    for vertical in ("free", "aided"):
        fi = free_inertial(log, None, vertical=vertical)
        assert fi.time_s[-1] - fi.start_s == pytest.approx(3600.0, abs=0.01)
        assert fi.max_ds_m < 5.0, vertical


@pytest.mark.slow   # ~25 s; keeps the default suite under 10 min on 2 cores
def test_ideal_unit_with_lever_arm_navigates_within_5_m():
    """The MEMS at a lever arm sees the rotation of the car about the reference point: its
    free-inertial velocity must match the velocity of the MEMS point, obtained here by
    differentiating the truth positions of that point (an independent computation)."""
    arm = np.array([0.8, -0.4, -0.3])
    result = cached_simulation("ideal", 2, 3600.0, tuple(arm))
    log = with_truth_reference(result)
    fi = free_inertial(log, None)
    assert fi.max_ds_m < 5.0
    tr = result.trajectory
    k = np.searchsorted(tr.time_s, fi.time_s)
    r_ref = transform.geodetic_to_ecef(tr.lat_rad[k], tr.lon_rad[k], tr.height_m[k])
    c_ne = transform.dcm_ecef_to_ned(tr.lat_rad[k], tr.lon_rad[k])
    c_bn = transform.quat_to_dcm(tr.quat_bn[k])
    r_mems = r_ref + np.einsum("kji,kj->ki", c_ne, c_bn @ arm)
    v_mems = np.einsum("kij,kj->ki", c_ne, np.gradient(r_mems, fi.time_s, axis=0))
    err = np.abs(fi.solution.vel_ned_m_s - v_mems)[1:-1, :2].max()
    assert err < 0.01                                     # m/s, horizontal
    lever_velocity = np.abs(v_mems - tr.vel_ned_m_s[k])[:, :2].max()
    assert lever_velocity > 0.1                           # the check is sensitive to the arm


def test_timeline_follows_the_paper(ideal_drive):
    tr = ideal_drive.trajectory
    speed = np.linalg.norm(tr.vel_ned_m_s, axis=1)
    t = tr.time_s
    assert ideal_drive.log.metadata.stationary_end_s == 740.0
    assert speed[t <= 740.0].max() < 1e-9                  # alignment: standing still
    driving = t > 740.0
    assert speed[driving].max() > 10.0
    # stops after the alignment: several, each at least a few seconds
    assert len(ideal_drive.drive.stops) >= 5
    euler = transform.quat_to_euler(tr.quat_bn)
    yaw_rate = np.gradient(np.unwrap(euler[:, 2]), t)
    assert yaw_rate.max() > 0.05 and yaw_rate.min() < -0.05      # turns both ways, rad/s
    pitch = euler[:, 1]
    assert pitch.max() > 0.02 and pitch.min() < -0.02             # uphill and downhill
    accel = np.gradient(speed, t)
    assert accel.max() > 1.0 and accel.min() < -1.5               # accelerating, braking
    lateral = speed * yaw_rate
    assert np.abs(lateral).max() < 4.0                            # a car, not a rally car
    assert tr.height_m.max() - tr.height_m.min() > 5.0            # hills change height


def test_measured_increments_follow_the_truth_coefficients():
    result = cached_simulation("gkv10-bench", 1)
    ideal = cached_simulation("ideal", 1)
    dt = 1.0 / result.log.metadata.mems_rate_hz
    true = ideal.log.mems                     # same seed: same trajectory and true increments
    np.testing.assert_array_equal(true.time_s, result.log.mems.time_s)
    k = result.truth.gyro.matrix
    drift = result.drifts["gyro_gm_rad_s"]
    expected = true.dtheta_rad @ (np.eye(3) + k).T + (result.truth.gyro.bias + drift) * dt
    noise = result.log.mems.dtheta_rad - expected
    arw = result.truth.gyro.noise_density
    np.testing.assert_allclose(noise.std(axis=0), arw * np.sqrt(dt), rtol=0.02)
    assert np.abs(noise.mean(axis=0)).max() < 5 * arw[0] * np.sqrt(dt) / np.sqrt(len(noise))


def test_reference_errors_match_their_reported_sigmas():
    result = cached_simulation("gkv10-bench", 1)
    ref = result.log.reference
    tr = result.trajectory
    idx = np.searchsorted(tr.time_s, ref.time_s)
    vel_err = ref.vel_ned_m_s - tr.vel_ned_m_s[idx]
    ratio = vel_err.std(axis=0) / ref.vel_sigma_m_s[0]
    assert np.all((ratio > 0.5) & (ratio < 1.5))          # GM with tau 60 s over ~80 taus


def test_same_seed_same_log_and_different_seed_differs():
    a = cached_simulation("gkv10-bench", 1, 60.0)
    b = cached_simulation("gkv10-bench", 1, 60.0)
    c = cached_simulation("gkv10-bench", 2, 60.0)
    assert a is b or np.array_equal(a.log.mems.dtheta_rad, b.log.mems.dtheta_rad)
    assert not np.allclose(a.truth.gyro.bias, c.truth.gyro.bias)


def test_profiles_have_the_documented_magnitudes():
    p = profiles.PROFILES
    assert p["gkv10"].gyro.bias_sigma == pytest.approx(10 * profiles.DEG_H)
    assert p["gkv10-bench"].gyro.bias_sigma == pytest.approx(0.4 * profiles.DEG_H)
    assert p["adis16488"].gyro.noise_density == pytest.approx(0.26 * profiles.DEG_SQRT_H)
    assert all(getattr(p["ideal"].gyro, f) == 0.0 for f in ("bias_sigma", "noise_density"))
