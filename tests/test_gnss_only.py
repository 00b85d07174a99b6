"""Calibration against GNSS alone (memscal.gnss_reference): the in-motion alignment finds
the MEMS attitude of any mounting, and on drives of the independent simulator (its own
trajectory, clocks and GNSS, RTK at 2 cm, a lever arm of 1 m) the coefficients fall within
their sigmas; a GNSS-only file goes through inspect and `memscal calibrate`."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from memscal.cli.main import main
from memscal.ekf import chi2_band
from memscal.errors import MemscalError
from memscal.gnss_reference import reference_kind, with_gnss_reference
from memscal.graph import calibrate
from memscal.graph.result import compare_with_truth
from memscal.io.writer import write_log
from memscal.nav import earth, gnss_alignment, transform
from memscal.nav.interpolate import slerp
from memscal.sim.independent import IndependentConfig, StreamTiming, simulate_independent

RTK = {"gnss_pos_sigma_m": (0.02, 0.02, 0.04), "gnss_vel_sigma_m_s": 0.02}
LEVER_M = (0.5, -0.3, -0.8)


def _drive(seed: int, driving_s: float, mount_deg=(0.0, 0.0, 0.0), **kw):
    return simulate_independent(IndependentConfig(
        seed=seed, driving_s=driving_s, stationary_s=120.0, reference_imu=None,
        mounting_rpy_deg=mount_deg, lever_arm_m=LEVER_M, **RTK, **kw))


def _gnss_only(log):
    return replace(log, reference=None, reference_imu=None)


@pytest.mark.parametrize("mount_deg", [(0.0, 0.0, 0.0), (180.0, -7.0, 185.0)])
def test_the_alignment_finds_the_attitude_of_any_mounting(mount_deg):
    sim = _drive(3, 420.0, mount_deg)
    log = sim.log
    al = gnss_alignment.align(log.mems, log.gnss)
    q_ref = slerp(log.reference.time_s, log.reference.quat_bn, al.time_s)
    c_true = transform.quat_to_dcm(q_ref) @ transform.euler_to_dcm(*np.radians(mount_deg))
    c_err = transform.quat_to_dcm(al.quat_bn) @ np.swapaxes(c_true, -1, -2)
    err_deg = np.degrees(np.linalg.norm(transform.quat_to_rotvec(transform.dcm_to_quat(c_err)),
                                        axis=1))
    # a linearization point: a degree (the accelerometer bias alone tilts it by its size)
    assert np.median(err_deg) < 1.0 and err_deg.max() < 3.0, (np.median(err_deg), err_deg.max())
    assert al.aligned_windows >= 3 and al.rest and al.rest[0][0] < 1.0


@pytest.mark.slow
def test_gnss_only_calibration_agrees_with_the_truth_within_its_sigmas():
    """Three seeds of 10 min with RTK: every seed >= 22 of 24 within 3 sigma (a true model
    leaves 0.065 per seed outside); the mean NEES inside the 99 % band of chi2(24)."""
    nees = []
    for seed in (1, 2, 4):
        sim = _drive(seed, 600.0)
        res = calibrate(_gnss_only(sim.log))
        cmp = compare_with_truth(res, sim.truth)
        assert cmp["within_3_sigma"] >= 22, (seed, cmp["error_sigma"])
        assert res.report["quality"]["verdict"] != "fail", res.report["quality"]["reasons"]
        assert res.report["solver"]["factors_used"]["attitude"] is False
        nees.append(cmp["nees"])
    lo, hi = chi2_band(24, len(nees), 0.99)
    assert lo <= np.mean(nees) <= hi, (nees, lo, hi)


def test_the_filter_calibrates_against_gnss_alone():
    """The EKF on the same kind of log: position and velocity updates only, consistent
    (>= 22 of 24 within 3 sigma, NEES below the chi2(24) 99.9 % point, 51.2)."""
    from memscal.ekf import run_ekf
    from memscal.ekf.result import coefficient_vector

    sim = _drive(2, 600.0)
    res = run_ekf(_gnss_only(sim.log))
    err = res.calibration_vector() - coefficient_vector(sim.truth)
    cov = res.calibration_covariance
    assert int(np.sum(np.abs(err) <= 3.0 * np.sqrt(np.diag(cov)))) >= 22
    assert float(err @ np.linalg.solve(cov, err)) < 51.2
    assert res.report["quality"]["verdict"] != "fail", res.report["quality"]["reasons"]


def test_an_undeclared_gnss_time_offset_is_found():
    """MEMS stamps 100 ms late against the GNSS, nothing declared: the coarse search finds
    it within 3 of its sigmas (the smoother's prior), the smoother within 3 of its own."""
    sim = _drive(1, 600.0, mems=StreamTiming(200.0, stamp_delay_s=0.1),
                 declare_mems_offset=False)
    assert sim.log.metadata.mems_time_offset_s is None
    res = calibrate(_gnss_only(sim.log))
    al = res.report["gnss_alignment"]
    coarse, sigma = al["time_offset_coarse_s"], al["time_offset_coarse_sigma_s"]
    assert al["time_offset_coarse_applied"] and abs(coarse + 0.1) < 3.0 * sigma, al
    to = res.report["time_offset"]
    assert abs(to["total_s"] + 0.1) < 3.0 * to["sigma_s"], to
    assert res.report["quality"]["verdict"] != "fail", res.report["quality"]["reasons"]
    assert compare_with_truth(res, sim.truth)["within_3_sigma"] >= 22


def test_a_gnss_jump_is_rejected_and_reported():
    """RTK fixes 2 m off for 3 s (a wrong ambiguity fix): 100 sigma, left out, said."""
    sim = _drive(1, 600.0)
    g = sim.log.gnss
    jump = (g.time_s > 400.0) & (g.time_s <= 403.0)
    lat, lon, h = (a.copy() for a in (g.lat_rad, g.lon_rad, g.height_m))
    lat[jump], lon[jump], h[jump] = transform.ned_offset_to_geodetic(
        lat[jump], lon[jump], h[jump], np.tile([2.0, 0.0, 0.0], (int(jump.sum()), 1)))
    res = calibrate(_gnss_only(replace(sim.log, gnss=replace(g, lat_rad=lat, lon_rad=lon,
                                                             height_m=h))))
    rejected = [r["time_s"] for r in res.report["reference_outliers"]["rejected"]]
    assert rejected and all(399.0 < t < 404.0 for t in rejected), rejected
    assert any("reference outliers" in r for r in res.report["quality"]["reasons"])
    assert compare_with_truth(res, sim.truth)["within_3_sigma"] >= 22
    assert not res.report["reference_model"]["adapted"]      # the jump is gone, not modelled


def test_a_gnss_only_file_is_inspected_and_calibrated(tmp_path, capsys):
    sim = _drive(5, 300.0)
    path = tmp_path / "gnss.mcap"
    write_log(path, _gnss_only(sim.log))
    assert main(["inspect", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["reference_kind"] == "gnss"
    out = tmp_path / "coefficients.json"
    assert main(["calibrate", str(path), "--out", str(out), "--quiet"]) == 0
    coeffs = json.loads(out.read_text())
    assert coeffs["report"]["solver"]["factors_used"]["attitude"] is False
    assert coeffs["report"]["reference_kind"] == "gnss"


def test_nothing_to_calibrate_against_is_a_clear_error(tmp_path, capsys):
    sim = _drive(5, 60.0)
    bare = replace(sim.log, reference=None, reference_imu=None, gnss=None)
    assert reference_kind(bare) == "none"
    with pytest.raises(MemscalError, match="neither /reference/nav with attitude nor /gnss/fix"):
        with_gnss_reference(bare)
    elsewhere = replace(sim.log, reference=None, reference_imu=None,
                        gnss=replace(sim.log.gnss, time_s=sim.log.gnss.time_s + 1e6))
    with pytest.raises(MemscalError, match="0 GNSS fixes inside the MEMS data"):
        with_gnss_reference(elsewhere)
    path = tmp_path / "bare.mcap"
    write_log(path, bare)
    assert main(["inspect", str(path)]) == 2
    assert "no reference to calibrate against" in capsys.readouterr().out


def test_without_a_standstill_the_gyro_bias_comes_from_the_motion():
    """A consumer unit (biases of tenths of a deg/s): the bias that makes the 20-s window
    fits agree is the true one to within 0.02 deg/s about the horizontal axes (the
    accelerometer errors of 30 mg and 2 % bend the fits a little); the vertical, which the
    windows hardly see, is left alone rather than fitted to those errors."""
    sim = simulate_independent(IndependentConfig(
        seed=2, profile="consumer", driving_s=600.0, stationary_s=0.0, reference_imu=None,
        factory_coefficients=False, **RTK))
    log = sim.log
    vel = gnss_alignment.gnss_velocity_ned(log.gnss)
    g_n = earth.gravity_ned(log.gnss.lat_rad, log.gnss.height_m)
    bias = gnss_alignment._motion_gyro_bias(log.mems, log.gnss.time_s, vel, g_n, np.zeros(3))
    true = sim.truth.gyro.bias
    assert np.degrees(np.abs(true)).max() > 0.3                # a bias worth finding
    err_deg_s = np.degrees(np.abs(bias - true))
    assert err_deg_s[:2].max() < 0.02, (np.degrees(bias), np.degrees(true))
    assert err_deg_s[2] <= np.degrees(abs(true[2])) + 0.02, (np.degrees(bias), np.degrees(true))


def _flipped_mounting_rpy_deg():
    """(180, 0, 180) deg followed by (0, -7, 5) deg, as roll, pitch, yaw (MEMS -> vehicle)."""
    c = (transform.euler_to_dcm(*np.radians([180.0, 0.0, 180.0]))
         @ transform.euler_to_dcm(*np.radians([0.0, -7.0, 5.0])))
    return tuple(np.degrees(transform.dcm_to_euler(c)))


@pytest.mark.slow
def test_a_car_recovers_a_flipped_mounting_against_gnss_alone():
    """--vehicle car on 10 min of RTK with the unit mounted (180, 0, 180) + (0, -7, 5) deg
    and declared level: the non-holonomic constraints tie pitch and yaw, the 1-m lever arm
    the roll; the mounting within 3 sigma on every axis, the coefficients within theirs."""
    from memscal.graph.config import SmootherConfig

    sim = simulate_independent(IndependentConfig(
        seed=1, driving_s=600.0, stationary_s=120.0, reference_imu=None,
        mounting_rpy_deg=_flipped_mounting_rpy_deg(), declared_mounting_rpy_deg=(0, 0, 0),
        lever_arm_m=LEVER_M, **RTK))
    res = calibrate(_gnss_only(sim.log), SmootherConfig(vehicle="car"))
    cmp = compare_with_truth(res, sim.truth)
    rep = res.report
    assert rep["vehicle"]["model"] == "car" and rep["standstill"]["used"]
    assert rep["mounting"]["estimated"] and rep["mounting"]["coarse"] is not None
    assert cmp["mounting"]["within_3_sigma"] == 3, cmp["mounting"]
    assert max(rep["mounting"]["sigma_deg"][1:]) < 0.1     # pitch and yaw: NHC
    assert cmp["within_3_sigma"] >= 22, cmp["error_sigma"]
    assert rep["quality"]["verdict"] != "fail", rep["quality"]["reasons"]


def _unseen_mounting(seed: int) -> dict:
    from memscal.graph.config import SmootherConfig
    from memscal.graph.groups import DEFAULT_GROUPS

    sim = simulate_independent(IndependentConfig(
        seed=seed, driving_s=300.0, stationary_s=60.0, reference_imu=None,
        mounting_rpy_deg=(0.0, 0.0, 0.0), lever_arm_m=(0.0, 0.0, 0.0), **RTK))
    res = calibrate(_gnss_only(sim.log),
                    SmootherConfig(estimate_groups=(*DEFAULT_GROUPS, "mounting")))
    return compare_with_truth(res, sim.truth)["mounting"]


def test_against_gnss_alone_the_mounting_sigma_is_honest():
    """GNSS alone, no lever arm, no vehicle constraints: little observes the rotation of
    the triads against the body, and what the sigma says must hold. Before the IMU factors
    carried the Earth rate's dependence on the attitude and exact matrix-to-bias maps, with
    10 sub-blocks, this seed's mounting came out 0.06 deg sure and 7-10 sigma off."""
    got = _unseen_mounting(1)
    assert got["within_3_sigma"] == 3, got


@pytest.mark.slow
def test_against_gnss_alone_the_mounting_sigma_is_honest_over_seeds():
    """The same on three seeds (before: 10, 3.5 and 4.9 sigma on the worst axis)."""
    worst = [max(abs(x) for x in _unseen_mounting(seed)["error_sigma"]) for seed in (1, 2, 3)]
    assert max(worst) < 3.0, worst
