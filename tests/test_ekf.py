"""The calibration EKF (memscal.ekf): error model against the nonlinear mechanization,
accuracy and consistency on simulated drives, observation switches, gating, lever arm, CLI."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import cached_simulation
from memscal.coefficients import load_coefficients
from memscal.ekf import EkfConfig, chi2_band, coefficient_vector, run_ekf
from memscal.ekf import model as M
from memscal.io.records import ReferenceNav
from memscal.nav import earth, strapdown, transform
from memscal.nav.free_inertial import free_inertial
from memscal.sim.drive import SimConfig, simulate
from memscal.sim.profiles import DEG_H, PROFILES, factory_prior

SRC = Path(__file__).resolve().parents[1] / "src"
BENCH = ("gkv10-bench", 1, 1500.0)          # 740 s stationary + 25 min of driving


@pytest.fixture(scope="module")
def bench():
    return cached_simulation(*BENCH)


@pytest.fixture(scope="module")
def bench_result(bench):
    return run_ekf(bench.log, EkfConfig())


def _z(result, truth):
    e = result.calibration_vector() - coefficient_vector(truth)
    return e / np.sqrt(np.diag(result.calibration_covariance)), e


def _prior_sigma(profile="gkv10-bench"):
    p = factory_prior(PROFILES[profile])
    return np.concatenate([p.gyro.bias_sigma, p.gyro.matrix_sigma.reshape(9),
                           p.accel.bias_sigma, p.accel.matrix_sigma.reshape(9)])


# ------------------------------------------------------------------------ building blocks

def test_chi2_band_matches_tabulated_quantiles():
    # chi2(24): 2.5 % = 12.401, 97.5 % = 39.364; chi2(240) / 10: 198.98 / 10, 284.80 / 10
    lo, hi = chi2_band(24, 1)
    assert lo == pytest.approx(12.401, rel=5e-3) and hi == pytest.approx(39.364, rel=5e-3)
    lo, hi = chi2_band(24, 10)
    assert lo == pytest.approx(19.898, rel=2e-3) and hi == pytest.approx(28.480, rel=2e-3)


def test_fold_calibration_is_exact():
    """Correcting with (b, K), then with the residuals (db, dK), equals correcting with the
    folded coefficients; calibration_jacobian is its derivative."""
    rng = np.random.default_rng(3)
    b, k = rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, (3, 3))
    db, dk = rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, (3, 3))
    w = rng.normal(0, 1, 3)
    meas = (np.eye(3) + k) @ ((np.eye(3) + dk) @ w + db) + b
    b2, k2 = M.fold_calibration(b, k, db, dk)
    assert np.allclose(np.linalg.solve(np.eye(3) + k2, meas - b2), w, atol=1e-14)
    j = M.calibration_jacobian(k, k)
    eps = 1e-7
    d = rng.normal(0, 1, 12) * eps
    b3, k3 = M.fold_calibration(b, k, db + d[:3], dk + d[3:].reshape(3, 3))
    lin = j[:12, :12] @ d
    assert np.allclose(np.concatenate([b3 - b2, (k3 - k2).ravel()]), lin, rtol=1e-5,
                       atol=1e-18)


# ------------------------------------------------------- error model vs nonlinear mechanization

def _mechanize(log, traj, k0, n, *, dpsi=None, dv=None, dp=None, bg=None, ba=None,
               kg=None, ka=None, bg_gm=None):
    """Strapdown run of the (ideal) log's samples k0..k0+n from the true state, with an
    initial error and/or residual sensor errors w_c = w + db + dK w (+ GM drift)."""
    mems = log.mems
    j0 = int(np.searchsorted(traj.time_s, mems.time_s[k0]))
    assert abs(traj.time_s[j0] - mems.time_s[k0]) < 1e-9
    q, v = traj.quat_bn[j0].copy(), traj.vel_ned_m_s[j0].copy()
    lat, lon, h = traj.lat_rad[j0], traj.lon_rad[j0], traj.height_m[j0]
    if dpsi is not None:                 # C_hat = (I + [psi x]) C
        q = transform.quat_mult(transform.quat_from_rotvec(dpsi), q)
    if dv is not None:
        v = v + dv
    if dp is not None:
        rm, rn = earth.principal_radii(lat)
        lat, lon, h = lat + dp[0] / (rm + h), lon + dp[1] / ((rn + h) * math.cos(lat)), h - dp[2]
    sl = slice(k0, k0 + n + 1)
    t = mems.time_s[sl]
    dts = np.diff(mems.time_s[k0 - 1:k0 + n + 1])[:, None]
    dth, dvl = mems.dtheta_rad[sl].copy(), mems.dvel_m_s[sl].copy()
    if kg is not None:
        dth = dth + dth @ kg.T
    if ka is not None:
        dvl = dvl + dvl @ ka.T
    if bg is not None:
        dth = dth + bg * dts
    if ba is not None:
        dvl = dvl + ba * dts
    if bg_gm is not None:
        dth = dth + bg_gm * np.exp(-(t - t[0]) / 600.0)[:, None] * dts
    return strapdown.integrate(strapdown.NavState(t[0], lat, lon, h, v, q), t, dth, dvl)


def _nav_error(a, b):
    """psi, dp (NED m), dv of solution a against b at their last sample."""
    psi = transform.quat_to_rotvec(transform.quat_mult(a.quat_bn[-1],
                                                       transform.quat_conj(b.quat_bn[-1])))
    rm, rn = earth.principal_radii(b.lat_rad[-1])
    h = b.height_m[-1]
    dp = [(a.lat_rad[-1] - b.lat_rad[-1]) * (rm + h),
          (a.lon_rad[-1] - b.lon_rad[-1]) * (rn + h) * math.cos(b.lat_rad[-1]),
          -(a.height_m[-1] - h)]
    return np.concatenate([psi, dp, a.vel_ned_m_s[-1] - b.vel_ned_m_s[-1]])


@pytest.fixture(scope="module")
def transition_30s(ideal_drive):
    """Nominal 30-s run from t = 900 s (driving, with turns) and the chained interval
    transitions of the filter's model over it (1-s intervals, default sub-steps)."""
    log, traj = ideal_drive.log, ideal_drive.trajectory
    k0, n_per, n_int = round(900.0 * 200), 200, 30
    nom = _mechanize(log, traj, k0, n_per * n_int)
    noise = M.SensorNoise(np.zeros(3), np.zeros(3), np.full(3, 1 / 600.0), np.zeros(3),
                          np.full(3, 1 / 600.0), np.zeros(3))
    a_tot, b_tot = np.eye(15), np.zeros((15, 24))
    mems = log.mems
    for s in range(0, n_per * n_int, n_per):
        sl = slice(s, s + n_per + 1)
        k = k0 + s
        kin = M.IntervalKinematics(np.diff(mems.time_s[k:k + n_per + 1]), nom.quat_bn[sl],
                                   mems.dtheta_rad[k + 1:k + n_per + 1],
                                   mems.dvel_m_s[k + 1:k + n_per + 1], nom.lat_rad[sl],
                                   nom.height_m[sl], nom.vel_ned_m_s[sl])
        a, b, _, _ = M.interval_transition(kin, noise, EkfConfig().substeps)
        a_tot, b_tot = a @ a_tot, a @ b_tot + b
    return log, traj, k0, n_per * n_int, nom, a_tot, b_tot


_RNG = np.random.default_rng(11)
_KG = _RNG.normal(0, 1e-3, (3, 3))
_KA = _RNG.normal(0, 1e-3, (3, 3))
PERTURBATIONS = {
    # name: (mechanization kwargs, initial nav error (15) or None, calibration (24) or None)
    "attitude": (dict(dpsi=np.array([2e-4, -3e-4, 1e-3])),
                 np.r_[2e-4, -3e-4, 1e-3, np.zeros(12)], None),
    "velocity": (dict(dv=np.array([0.05, -0.03, 0.02])),
                 np.r_[np.zeros(9), 0.05, -0.03, 0.02, np.zeros(3)], None),
    "position": (dict(dp=np.array([3.0, -2.0, 1.0])),
                 np.r_[np.zeros(6), 3.0, -2.0, 1.0, np.zeros(6)], None),
    "gyro bias": (dict(bg=np.array([1e-5, -2e-5, 3e-5])), None,
                  np.r_[1e-5, -2e-5, 3e-5, np.zeros(21)]),
    "accel bias": (dict(ba=np.array([1e-3, -2e-3, 3e-3])), None,
                   np.r_[np.zeros(12), 1e-3, -2e-3, 3e-3, np.zeros(9)]),
    "gyro K": (dict(kg=_KG), None, np.r_[np.zeros(3), _KG.ravel(), np.zeros(12)]),
    "accel K": (dict(ka=_KA), None, np.r_[np.zeros(15), _KA.ravel()]),
    "gyro GM drift": (dict(bg_gm=np.array([1e-5, 2e-5, -1e-5])),
                      np.r_[np.zeros(3), 1e-5, 2e-5, -1e-5, np.zeros(9)], None),
}


@pytest.mark.parametrize("case", list(PERTURBATIONS))
def test_error_model_matches_two_strapdown_runs(transition_30s, case):
    """Phi dx over 30 s of driving (linear model, the filter's own transition) equals the
    difference of a perturbed and the nominal strapdown run: right signs, right size."""
    log, traj, k0, n, nom, a_tot, b_tot = transition_30s
    kw, x0, cal = PERTURBATIONS[case]
    actual = _nav_error(_mechanize(log, traj, k0, n, **kw), nom)
    pred = np.zeros(15)
    if x0 is not None:
        pred += a_tot @ x0
    if cal is not None:
        pred += b_tot @ cal
    pred = pred[np.r_[M.PSI, M.DP, M.DV]]
    assert np.linalg.norm(actual) > 0
    # second-order effects of the perturbations (1e-3 rad, 1e-3 K) are ~1e-3 relative
    assert np.linalg.norm(pred - actual) < 0.01 * np.linalg.norm(actual), (pred, actual)
    assert pred @ actual > 0.99 * np.linalg.norm(pred) * np.linalg.norm(actual)


# ------------------------------------------------------------------- accuracy and consistency

def test_bench_drive_gyro_biases_within_3_sigma_and_much_better_than_prior(bench,
                                                                         bench_result):
    z, e = _z(bench_result, bench.truth)
    sig = np.sqrt(np.diag(bench_result.calibration_covariance))
    prior = _prior_sigma()
    assert np.all(np.abs(z[0:3]) < 3.0), z[0:3]
    # observable terms: gyro drifts, the yaw-rate column of Kg, accel biases' sums
    assert np.all(sig[0:3] < 0.1 * prior[0:3]), sig[0:3] / DEG_H
    kg_col_z = [3 + 2, 3 + 5, 3 + 8]              # Kg[:, 2], sensitivity to the yaw rate
    assert np.all(sig[kg_col_z] < 0.05 * prior[kg_col_z])
    # the estimates are not just consistent but accurate: < 0.05 deg/h
    assert np.all(np.abs(e[0:3]) < 0.05 * DEG_H)
    # all 24 calibration errors are within 4 sigma
    assert np.all(np.abs(z) < 4.0), z


def test_ekf_coefficients_shrink_free_inertial_ds(bench, bench_result):
    factory = free_inertial(bench.log, None)
    ekf = free_inertial(bench.log, bench_result.coefficients)
    assert factory.final_ds_m > 5e3                  # the bench-calibrated unit: km
    assert ekf.final_ds_m < factory.final_ds_m / 4.0
    assert ekf.max_ds_m < factory.max_ds_m / 4.0


def test_innovations_are_consistent_and_nothing_is_gated(bench_result):
    gating = bench_result.report["ekf"]["gating"]
    for name, g in gating.items():
        assert g["rejected"] == 0, name
        assert 0.85 < g["mean_nis"] < 1.15, (name, g["mean_nis"])


def test_switching_off_increment_observations_degrades_the_estimates(bench, bench_result):
    without = run_ekf(bench.log, EkfConfig(use_theta=False, use_va=False))
    s_with = np.sqrt(np.diag(bench_result.calibration_covariance))
    s_without = np.sqrt(np.diag(without.calibration_covariance))
    # the scale factors and skews lose most: the yaw-rate column Kg[:, 2] by > 10x
    assert np.all(s_without[3:12] > 2.0 * s_with[3:12])
    kg_col_z = [5, 8, 11]
    assert np.all(s_without[kg_col_z] > 10.0 * s_with[kg_col_z])
    assert np.median(s_without[15:24] / s_with[15:24]) > 1.5          # Ka
    # the drifts less: with a navigation-grade reference, velocity alone observes them
    # through the tilt and heading errors, and the in-run Gauss-Markov drift (0.02 deg/h,
    # 600 s) limits the systematic part either way
    assert np.all(s_without[0:3] > 1.05 * s_with[0:3])
    assert s_without[2] > 1.2 * s_with[2]
    assert without.report["ekf"]["gating"]["theta"]["accepted"] == 0
    # and the estimate is still consistent (position/velocity carry less information)
    z, _ = _z(without, bench.truth)
    assert np.all(np.abs(z) < 4.0), z


def test_derived_reference_increments(bench, bench_result):
    """Without the reference IMU: increments from the reference attitude and velocity."""
    res = run_ekf(bench.log, EkfConfig(reference_increments="derived"))
    assert res.report["ekf"]["reference_increments"] == "derived"
    assert bench_result.report["ekf"]["reference_increments"] == "imu"
    z, _ = _z(res, bench.truth)
    assert np.all(np.abs(z[0:3]) < 3.0), z[0:3]
    assert np.all(np.abs(z) < 4.0), z
    sig = np.sqrt(np.diag(res.calibration_covariance))
    assert np.all(sig[0:3] < 0.1 * _prior_sigma()[0:3])
    g = res.report["ekf"]["gating"]
    assert all(v["rejected"] == 0 for v in g.values())
    assert 0.85 < g["theta"]["mean_nis"] < 1.15
    # a log without a reference IMU selects the derived increments by itself
    log = copy.copy(bench.log)
    log.reference_imu = None
    auto = run_ekf(log, EkfConfig(end_s=900.0))
    assert auto.report["ekf"]["reference_increments"] == "derived"
    with pytest.raises(Exception, match="no reference IMU"):
        run_ekf(log, EkfConfig(reference_increments="imu"))


def test_position_outlier_is_rejected_and_reported(bench):
    log = copy.copy(bench.log)
    r = log.reference
    lat = r.lat_rad.copy()
    jump = (r.time_s > 899.7) & (r.time_s < 900.3)        # 50 m north for 0.6 s
    rm, _ = earth.principal_radii(lat[jump])
    lat[jump] += 50.0 / (rm + r.height_m[jump])
    log.reference = ReferenceNav(r.time_s, lat, r.lon_rad, r.height_m, r.vel_ned_m_s,
                                 r.quat_bn, r.pos_sigma_m, r.vel_sigma_m_s, r.att_sigma_rad)
    res = run_ekf(log, EkfConfig(end_s=1000.0))
    g = res.report["ekf"]["gating"]
    assert g["position"]["rejected"] == 1                 # the north component of one epoch
    assert g["position"]["first_rejections_s"] == [pytest.approx(900.01, abs=0.6)]
    assert g["velocity"]["rejected"] == 0 and g["theta"]["rejected"] == 0
    k = int(np.argmin(np.abs(res.history.time_s - 900.01)))
    assert res.history.rejected[k, 0] and res.history.normalized_innovation[k, 0] < -50.0
    assert res.coefficients.report["ekf"]["gating"]["position"]["rejected"] == 1
    # with a gate too wide to reject it, the jump is absorbed instead
    wide = run_ekf(log, EkfConfig(end_s=1000.0, gate_sigma=1e6))
    assert wide.report["ekf"]["gating"]["position"]["rejected"] == 0


def test_lever_arm_between_mems_and_reference_is_accounted():
    sim = cached_simulation("gkv10-bench", 4, 600.0, (1.2, -0.6, 0.4))
    res = run_ekf(sim.log, EkfConfig())
    g = res.report["ekf"]["gating"]
    for name, v in g.items():
        assert v["rejected"] == 0, name
        assert 0.8 < v["mean_nis"] < 1.2, (name, v["mean_nis"])
    z, _ = _z(res, sim.truth)
    assert np.all(np.abs(z[0:3]) < 3.0) and np.all(np.abs(z) < 4.0), z


def test_mounting_rotation_of_the_mems_unit_is_accounted(bench):
    """The MEMS unit mounted upside down and turned by 90 deg (mounting roll 180, yaw 90,
    pitch 2 deg): its data and true coefficients are the simulated ones re-expressed in the
    rotated sensor axes, ``K' = C^T K C``, ``b' = C^T b`` with C = C_mems->reference."""
    rpy = np.array([np.pi, np.deg2rad(2.0), np.pi / 2])
    c = transform.quat_to_dcm(transform.euler_to_quat(*rpy))
    log = copy.copy(bench.log)
    log.metadata = copy.copy(log.metadata)
    log.metadata.mounting_rpy_rad = rpy
    m = log.mems
    log.mems = type(m)(m.time_s, m.dtheta_rad @ c, m.dvel_m_s @ c)      # rows: C^T x
    truth = copy.deepcopy(bench.truth)
    for sc in (truth.gyro, truth.accel):
        sc.bias, sc.matrix = c.T @ sc.bias, c.T @ sc.matrix @ c
    res = run_ekf(log, EkfConfig(end_s=1400.0))
    g = res.report["ekf"]["gating"]
    assert all(v["rejected"] == 0 for v in g.values())
    assert all(0.8 < v["mean_nis"] < 1.2 for v in g.values()), g
    z, _ = _z(res, truth)
    assert np.all(np.abs(z[0:3]) < 3.0) and np.all(np.abs(z) < 4.0), z
    sig = np.sqrt(np.diag(res.calibration_covariance))
    assert np.all(sig[0:3] < 0.2 * _prior_sigma()[0:3])


def test_reference_outage_skips_observations_and_says_so(bench):
    log = copy.copy(bench.log)
    r = log.reference
    keep = (r.time_s < 1000.0) | (r.time_s > 1010.0)
    log.reference = ReferenceNav(r.time_s[keep], r.lat_rad[keep], r.lon_rad[keep],
                                 r.height_m[keep], r.vel_ned_m_s[keep], r.quat_bn[keep],
                                 r.pos_sigma_m[keep], r.vel_sigma_m_s[keep],
                                 r.att_sigma_rad[keep])
    ri = log.reference_imu
    keep = (ri.time_s < 1050.0) | (ri.time_s > 1052.0)
    log.reference_imu = type(ri)(ri.time_s[keep], ri.dtheta_rad[keep], ri.dvel_m_s[keep])
    res = run_ekf(log, EkfConfig(end_s=1100.0))
    g = res.report["ekf"]["gating"]
    assert g["position"]["skipped_reference_gap"] == 10          # epochs 1000.01 .. 1009.01
    assert g["velocity"]["skipped_reference_gap"] == 10
    assert g["theta"]["skipped_reference_gap"] == 3              # intervals touching the gap
    assert all(v["rejected"] == 0 for v in g.values())
    k = int(np.argmin(np.abs(res.history.time_s - 1005.01)))
    assert np.all(np.isnan(res.history.normalized_innovation[k, 0:6]))
    derived = run_ekf(log, EkfConfig(end_s=1100.0, reference_increments="derived"))
    assert derived.report["ekf"]["gating"]["theta"]["skipped_reference_gap"] == 11


@pytest.mark.slow   # ~25 s; keeps the default suite under 10 min on 2 cores
def test_nees_of_calibration_states_over_three_seeds():
    """The smaller version of benchmarks/bench_ekf.py: 3 drives of 15 min."""
    nees = []
    for seed in (21, 22, 23):
        sim = cached_simulation("gkv10-bench", seed, 900.0)
        res = run_ekf(sim.log, EkfConfig())
        e = res.calibration_vector() - coefficient_vector(sim.truth)
        c = res.calibration_covariance
        d = np.sqrt(np.diag(c))
        nees.append(float((e / d) @ np.linalg.solve(c / np.outer(d, d), e / d)))
    lo, hi = chi2_band(24, 3)
    assert lo <= np.mean(nees) <= hi, (nees, lo, hi)


# ---------------------------------------------------------------------------- result and CLI

def test_result_coefficients_history_and_report(bench, bench_result, tmp_path):
    c = bench_result.coefficients
    assert c.source_kind == "ekf" and c.unit_serial == bench.log.metadata.unit_serial
    assert c.gyro.gauss_markov is not None and c.accel.noise_density is not None
    assert np.allclose(np.diag(bench_result.calibration_covariance),
                       np.concatenate([c.gyro.bias_sigma, c.gyro.matrix_sigma.ravel(),
                                       c.accel.bias_sigma, c.accel.matrix_sigma.ravel()]) ** 2)
    ek = c.report["ekf"]
    for key in ("gating", "run_time_s", "update_epochs", "scalar_updates",
                "calibration_covariance", "calibration_state_names", "prior_source"):
        assert key in ek
    assert ek["update_epochs"] == bench_result.history.time_s.size
    assert len(ek["calibration_state_names"]) == 24
    hist = bench_result.history
    assert np.all(np.isfinite(hist.gyro_bias)) and hist.sigma.shape[1] == M.N_STATE
    assert np.allclose(hist.gyro_bias[-1], c.gyro.bias)
    # the navigation corrections fed back at each epoch: a GKV-10-class unit drifts from
    # the reference by microradians and centimetres per 1-s interval (they were all zero
    # while the history took them after the reset)
    corr = hist.nav_correction
    rms = np.sqrt(np.mean(corr**2, axis=0))
    assert np.all((1e-8 < rms[0:3]) & (rms[0:3] < 1e-4))          # psi, rad
    assert np.all((1e-4 < rms[3:6]) & (rms[3:6] < 0.5))           # dp, m
    assert np.all((1e-6 < rms[6:9]) & (rms[6:9] < 0.02))          # dv, m/s
    # sigmas shrink with time, the report keeps a downsampled copy
    assert np.all(hist.sigma[-1, M.BG] < hist.sigma[0, M.BG])
    down = c.report["history"]
    assert len(down["time_s"]) <= EkfConfig().history_report_points + 1
    path = tmp_path / "h.npz"
    hist.save_npz(path)
    with np.load(path) as npz:
        assert npz["gyro_gm"].shape == hist.gyro_gm.shape
        assert list(npz["state_names"])[:3] == ["psi_n", "psi_e", "psi_d"]
    from memscal.coefficients import CoefficientSet, save_coefficients
    save_coefficients(c, tmp_path / "c.json")
    back = load_coefficients(tmp_path / "c.json")
    assert isinstance(back, CoefficientSet) and np.allclose(back.gyro.matrix, c.gyro.matrix)
    assert back.report["ekf"]["gating"]["position"]["rejected"] == 0


def _ekf_command() -> list[str]:
    return [sys.executable, "-m", "memscal", "ekf"]


def _run_cli(*args):
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.run([*_ekf_command(), *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def test_cli_on_a_log_file(tmp_path):
    from memscal.io.writer import write_log

    sim = simulate(SimConfig(profile="gkv10-bench", seed=5, driving_s=90.0, stationary_s=30.0))
    write_log(tmp_path / "drive.mcap", sim.log)
    out, hist = tmp_path / "ekf.json", tmp_path / "hist.npz"
    proc = _run_cli(tmp_path / "drive.mcap", "--out", out, "--history", hist, "--json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["updates"] > 100 and summary["reference_increments"] == "imu"
    c = load_coefficients(out)
    assert c.source_kind == "ekf"
    assert c.report["ekf"]["gating"]["theta"]["accepted"] > 0
    with np.load(hist) as npz:
        assert npz["time_s"].size == summary["updates"]
    # observation switches, update interval and a factory prior file
    from memscal.coefficients import save_coefficients
    save_coefficients(factory_prior(PROFILES["gkv10-bench"]), tmp_path / "f.json")
    proc = _run_cli(tmp_path / "drive.mcap", "-o", tmp_path / "b.json", "--no-theta",
                    "--no-va", "--update-dt", "0.5", "--factory", tmp_path / "f.json", "-q")
    assert proc.returncode == 0, proc.stderr
    assert "gating" in proc.stdout
    b = load_coefficients(tmp_path / "b.json")
    assert b.report["ekf"]["gating"]["theta"]["used"] is False
    assert b.report["ekf"]["prior_source"].startswith("factory file")
    assert b.report["ekf"]["update_epochs"] > 2 * c.report["ekf"]["update_epochs"] - 5
    # errors: one clear message, exit 2
    proc = _run_cli(tmp_path / "missing.mcap", "-o", tmp_path / "x.json")
    assert proc.returncode == 2 and "memscal ekf: error:" in proc.stderr
    proc = _run_cli(tmp_path / "drive.mcap", "-o", tmp_path / "x.json", "--no-position",
                    "--no-velocity", "--no-theta", "--no-va")
    assert proc.returncode == 2 and "switched off" in proc.stderr
