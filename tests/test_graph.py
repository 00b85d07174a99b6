"""The factor-graph smoother (memscal.graph) on simulated drives with known truth."""

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import cached_simulation, ideal_keyframe_measurements
from memscal.graph import Smoother, SmootherConfig, calibrate, solve_batch_lm
from memscal.graph import factors as fx
from memscal.graph.result import compare_with_truth

#: 10 minutes of driving after 2 minutes standing: quick, and every coefficient moves
SHORT = ("gkv10-bench", 3, 600.0, (0.0, 0.0, 0.0), 120.0)


@pytest.fixture(scope="module")
def short_drive():
    return cached_simulation(*SHORT)


@pytest.fixture(scope="module")
def short_result(short_drive):
    return calibrate(short_drive.log, SmootherConfig())


def test_preintegrated_deltas_match_the_true_trajectory():
    """Earth rate, Coriolis and gravity handling: with an ideal IMU and the true reference,
    gtsam's prediction from our exact deltas reproduces the next keyframe."""
    m, n = ideal_keyframe_measurements(600.0, 120.0)
    ref = m["ref"]
    import gtsam

    rot, vel = [], []
    for k in range(n):
        dr = gtsam.Rot3.Expmap(m["phi"][k]).matrix()
        rot.append(gtsam.Rot3.Logmap(gtsam.Rot3(dr.T @ ref.rot_be[k].T @ ref.rot_be[k + 1])))
        dt = m["dt"][k]
        vel.append(ref.rot_be[k].T @ (ref.vel_e[k + 1] - ref.vel_e[k]
                                      - ref.gravity_e[k] * dt) - m["dvel"][k])
    assert np.abs(rot).max() < 1e-7          # rad per 1 s interval (0.02 deg/h would be 1e-7)
    assert np.abs(np.mean(vel, axis=0)).max() < 1e-7     # m/s, no systematic error
    assert np.abs(vel).max() < 1e-5


def _interval_mismatch(log):
    """Per keyframe interval, the rotation (rad) and velocity (m/s) between the reference
    IMU's and the MEMS's preintegrated deltas. The time offset held: the keyframes may then
    start on the first sample (an estimated offset keeps them TAU_LIN_MAX_S inside)."""
    import gtsam

    cal = Smoother(log.metadata, SmootherConfig(estimate_time_offset=False))
    cal.add(log.mems, log.reference, log.reference_imu)
    cal._flush_clocks()
    kf = cal._keyframes(final=True)
    m = cal._measurements(kf, cal._final_ranges(kf.size - 1), cal.lin)
    g = m["ref"].gravity_e
    rot, vel = [], []
    for k in range(kf.size - 1):
        ref = fx.imu_factor(k, m["rimu_w"][k], m["rimu_a"][k], m["rimu_dt"][k], g[k], 1e-6,
                            1e-5, 1e-8).preintegratedMeasurements()
        mems = fx.imu_factor(k, m["w_sub"][k], m["a_sub"][k], m["dt_sub"][k], g[k], 1e-6,
                             1e-5, 1e-8).preintegratedMeasurements()
        rot.append(gtsam.Rot3.Logmap(gtsam.Rot3(ref.deltaRij().matrix().T
                                                @ mems.deltaRij().matrix())))
        vel.append(mems.deltaVij() - ref.deltaVij())
    return kf, np.abs(rot), np.abs(vel)


def test_reference_imu_intervals_hold_what_the_mems_ones_hold():
    """With an ideal MEMS unit, the reference IMU's preintegrated deltas of every keyframe
    interval equal the MEMS ones up to the reference IMU's own noise and bias (0.002
    deg/sqrt(h), 0.005 m/s/sqrt(h), 0.01 deg/h, 0.02 mg: ~6e-7 rad and ~3e-4 m/s per 1 s).
    The first interval, whose keyframe sits on the first reference IMU sample, once lost
    that sample: 10 ms of specific force, 0.098 m/s."""
    sim = cached_simulation("ideal", 3, 600.0, (0.0, 0.0, 0.0), 120.0)
    assert sim.log.reference_imu.time_s[0] == pytest.approx(0.01)
    kf, rot, vel = _interval_mismatch(sim.log)
    assert kf.time_s[0] == pytest.approx(0.01)
    assert rot.max() < 5e-6                        # rad per interval
    assert vel.max() < 2e-3                        # m/s per interval


def test_reference_imu_intervals_at_a_sub_sample_phase():
    """The MEMS on its own 100 Hz oscillator, 2.5 ms after the reference IMU's samples:
    every interval of the reference IMU is cut at the keyframe instants (its samples split
    by the interpolated running integral), so the two IMUs still hold the same motion: 2e-6
    rad and 4e-4 m/s at most, the reference IMU's noise. Taking whole reference samples from
    the keyframe on (as memscal did) shifted intervals by a sample fraction: 8e-5 rad and
    0.098 m/s."""
    from memscal.sim.independent import IndependentConfig, StreamTiming, simulate_independent

    sim = simulate_independent(IndependentConfig(
        profile="ideal", seed=3, driving_s=300.0, stationary_s=30.0,
        mems=StreamTiming(100.0, phase_s=2.5e-3, rate_error_ppm=30.0)))
    _, rot, vel = _interval_mismatch(sim.log)
    assert rot.max() < 5e-6
    assert vel.max() < 2e-3


def test_estimates_are_within_3_sigma_of_truth(short_drive, short_result):
    cmp = compare_with_truth(short_result, short_drive.truth)
    assert cmp["within_3_sigma"] >= 23                    # of 24
    assert cmp["nees"] < 51.2                              # chi2(24) 99.9 % quantile
    # gyro biases are what the product exists for: well below the 0.4 deg/h prior
    deg_h = np.pi / 180 / 3600
    assert np.all(short_result.sigma[fx.SL_BG] < 0.05 * deg_h)


def test_observability_report_flags_what_a_car_cannot_excite(short_result):
    obs = short_result.report["observability"]["posterior_over_prior_sigma"]
    # the accelerometers' sensitivity to the vertical (gravity) axis is confounded with
    # their biases on a drive without large roll and pitch: near the prior
    assert obs["accel.matrix[0][2]"] > 0.5 and obs["accel.matrix[1][2]"] > 0.5
    # gyro biases and the yaw-rate scale factor are well determined
    assert obs["gyro.bias[0]"] < 0.2 and obs["gyro.matrix[2][2]"] < 0.1
    assert "accel.matrix[0][2]" in short_result.report["observability"]["poorly_determined"]


def test_streaming_elimination_and_batch_lm_reach_the_same_optimum(short_drive):
    """Same graph (first linearization, no chunk relinearization): the chunked elimination
    fed as the log streams (memscal.graph.elimination) vs Levenberg-Marquardt on the whole
    graph."""
    cfg = SmootherConfig(relinearize_chunks=False)
    cal = Smoother(short_drive.log.metadata, cfg)
    log = short_drive.log
    for lo in np.arange(0.0, log.mems.time_s[-1], 100.0):   # stream 100 s at a time
        sl = np.searchsorted(log.mems.time_s, [lo, lo + 100.0])
        rs = np.searchsorted(log.reference.time_s, [lo, lo + 100.0])
        ri = np.searchsorted(log.reference_imu.time_s, [lo, lo + 100.0])
        cal.add(log.mems.slice(*sl), type(log.reference)(**{
            k: None if v is None else v[rs[0]:rs[1]] for k, v in log.reference.__dict__.items()}),
            log.reference_imu.slice(*ri))
        cal.step()
    est = cal.step(final=True) or cal.partials[-1]
    c_lm, cov_lm = solve_batch_lm(log, cfg)
    sigma = np.sqrt(np.diag(cov_lm))
    assert np.max(np.abs(est.calibration - c_lm) / sigma) < 0.01
    np.testing.assert_allclose(est.sigma, sigma, rtol=1e-3)


def test_final_solvers_agree_and_relinearization_converges(short_drive, short_result):
    """The chunked QR solves (streaming and final, the default) against Levenberg-Marquardt
    on the whole graph held at once: coefficients within 1e-3 sigma, sigmas within 1e-4
    (issue 14 asks 0.01 sigma of the bounded-memory path)."""
    other = calibrate(short_drive.log, SmootherConfig(final_solver="lm"))
    assert np.max(np.abs(other.calibration - short_result.calibration)
                  / short_result.sigma) < 1e-3
    np.testing.assert_allclose(other.sigma, short_result.sigma, rtol=1e-4)
    history = short_result.report["solver"]["outer_iterations"]
    assert history[-1]["max_move_sigma"] < SmootherConfig().convergence_sigma
    # the recorded Gauss-Newton steps: one from the streaming solution on this drive, and
    # it is the pass's own move of C (max_move_sigma, measured from the linearization
    # point in the streaming sigmas, which the final ones differ from by ~1e-3)
    first = history[0]
    assert len(first["gauss_newton_steps_sigma"]) == 1
    assert first["gauss_newton_steps_sigma"][0] == pytest.approx(first["max_move_sigma"],
                                                                 rel=0.05)
    assert other.report["solver"]["outer_iterations"][-1]["gauss_newton_steps_sigma"] is None


def test_reference_attitude_is_left_out_when_its_imu_is_in_the_graph(short_result):
    """By default the reference attitude enters only without reference IMU increments: the
    reference computed it from that same IMU (SmootherConfig.use_attitude)."""
    assert short_result.report["solver"]["factors_used"]["attitude"] is False
    assert SmootherConfig(use_attitude=True).attitude_used(True) is True
    assert SmootherConfig(use_attitude=False).attitude_used(False) is False


def test_partial_estimates_while_streaming(short_result):
    parts = short_result.partials
    assert len(parts) >= 5
    assert np.all(np.isfinite(parts[0].sigma))
    # the gyro-bias sigma shrinks as data arrive
    assert parts[-1].sigma[0] < 0.5 * parts[0].sigma[0]
    assert [p.time_s for p in parts] == sorted(p.time_s for p in parts)


def test_increment_factors_are_what_makes_the_drifts_observable(short_drive, short_result):
    without = calibrate(short_drive.log, SmootherConfig(use_increments=False))
    ratio = without.sigma[fx.SL_BG] / short_result.sigma[fx.SL_BG]
    assert np.all(ratio > 1.2)
    assert without.report["solver"]["factors_used"]["increments"] is False


def test_without_reference_imu_increments_come_from_attitude_and_velocity(short_drive):
    log = copy.copy(short_drive.log)
    log.reference_imu = None
    res = calibrate(log, SmootherConfig())
    assert res.report["solver"]["factors_used"]["increments_from"] == \
        "reference attitude and velocity"
    assert res.report["solver"]["factors_used"]["attitude"] is True
    cmp = compare_with_truth(res, short_drive.truth)
    assert cmp["within_3_sigma"] >= 23 and cmp["nees"] < 51.2


def test_lever_arm_between_mems_and_reference_is_handled():
    """MEMS 0.9 m from the reference: pose, velocity and velocity-increment factors must
    move the reference to the MEMS sensor, else the centripetal terms bias the result."""
    sim = cached_simulation("gkv10-bench", 4, 600.0, (0.8, -0.4, -0.3), 120.0)
    res = calibrate(sim.log, SmootherConfig())
    cmp = compare_with_truth(res, sim.truth)
    assert cmp["within_3_sigma"] >= 23 and cmp["nees"] < 51.2
    # the same data with the lever arm left out of the metadata: far off (NEES ~4500)
    log = copy.copy(sim.log)
    log.metadata = copy.copy(log.metadata)
    log.metadata.lever_arm_m = np.zeros(3)
    assert compare_with_truth(calibrate(log, SmootherConfig()), sim.truth)["nees"] > 200


def test_a_gap_in_the_mems_data_breaks_the_chain_but_not_the_result(short_drive):
    from memscal.io.records import ImuSamples

    log = copy.copy(short_drive.log)
    m, t = log.mems, log.mems.time_s
    keep = ~((t > 300.0) & (t < 302.5))          # 2.5 s of samples lost
    log.mems = ImuSamples(m.time_s[keep], m.dtheta_rad[keep], m.dvel_m_s[keep],
                          m.temperature_c[keep], m.counter[keep])
    res = calibrate(log, SmootherConfig())
    kinds = res.report["residuals"]
    assert kinds["imu"]["factors"] < kinds["drift"]["factors"]   # intervals with the gap
    cmp = compare_with_truth(res, short_drive.truth)
    assert cmp["within_3_sigma"] >= 23 and cmp["nees"] < 51.2


def test_calibrate_cli_writes_the_coefficients_file(tmp_path, short_drive):
    from memscal.coefficients import load_coefficients, save_coefficients
    from memscal.io.writer import write_log

    log_path, truth_path, out = tmp_path / "d.mcap", tmp_path / "t.json", tmp_path / "r.json"
    write_log(log_path, short_drive.log)
    save_coefficients(short_drive.truth, truth_path)
    proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(log_path),
                           "--out", str(out), "--truth", str(truth_path), "--quiet",
                           "--report", str(tmp_path / "r.png")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    coeffs = load_coefficients(out)
    assert coeffs.source_kind == "smoother"
    doc = json.loads(out.read_text())
    assert doc["report"]["truth_comparison"]["within_3_sigma"] >= 23
    assert doc["gyro"]["gauss_markov"]["A"] and doc["report"]["observability"]
    assert (tmp_path / "r.png").stat().st_size > 20_000
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(bad), "--out",
                           str(tmp_path / "x.json")], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "bad.mcap" in proc.stderr


@pytest.mark.slow
def test_one_hour_drive_meets_the_paper_result():
    """1-hour gkv10-bench drive: coefficients within 3 sigma, dS with the estimate within
    1.5x of dS with the true systematic coefficients and >= 6x below factory only."""
    from memscal.nav.free_inertial import free_inertial

    sim = cached_simulation("gkv10-bench", 2, 3600.0)
    res = calibrate(sim.log, SmootherConfig())
    assert compare_with_truth(res, sim.truth)["within_3_sigma"] >= 23
    est = free_inertial(sim.log, res.coefficients).max_ds_m
    true = free_inertial(sim.log, sim.truth).max_ds_m
    factory = free_inertial(sim.log, None).max_ds_m
    assert est <= 1.5 * true
    assert factory >= 6.0 * est
