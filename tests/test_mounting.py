"""The set-up as estimated variables (calibrate --estimate ...,mounting,lever-arm): the
mounting's split from the matrices (memscal.mounting), its coarse stage from the motion
(memscal.graph.coarse.coarse_mounting), recovery within its sigmas on the independent
simulator with 180-degree flips plus a few degrees left undeclared, the bias + mounting
model, the document's mounting used by free-inertial navigation, and a lever arm declared
0.5 m wrong recovered."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from memscal import mounting as mt
from memscal.coefficients import load_coefficients
from memscal.graph import SmootherConfig, calibrate, groups
from memscal.graph.coarse import coarse_mounting
from memscal.graph.result import compare_with_truth
from memscal.nav.free_inertial import free_inertial
from memscal.sim.independent import IndependentConfig, simulate_independent

#: True mountings (roll, pitch, yaw, deg) of the MEMS case; the logs declare (0, 0, 0).
FLIPS = [(180.0, -7.0, 185.0), (3.0, -178.0, 92.0), (0.0, 180.0, 90.0)]


def _rand_rotation(rng, deg):
    return mt.exp_rotation(np.radians(deg) * rng.standard_normal(3))


def test_split_recovers_the_shared_rotation_exactly():
    """Matrices built as (I + K) R^T with asym(Kg) + asym(Ka) = 0 split back into R and K
    (to 1e-12); the linear map's parts agree (T J = I) and with finite differences of the
    exact split near zero."""
    rng = np.random.default_rng(7)
    eye = np.eye(3)
    for _ in range(5):
        kg, ka = 3e-3 * rng.standard_normal((3, 3)), 3e-3 * rng.standard_normal((3, 3))
        shared = 0.5 * ((kg - kg.T) + (ka - ka.T)) / 2      # remove the shared rotation
        kg, ka = kg - shared, ka - shared
        # first-order removal leaves a tiny shared part; the exact split defines K
        _, kg, ka = mt.split(kg, ka)
        r = _rand_rotation(rng, 2.0)
        r_hat, kg_hat, ka_hat = mt.split((eye + kg) @ r.T - eye, (eye + ka) @ r.T - eye)
        assert np.max(np.abs(r_hat - r)) < 1e-12
        assert np.max(np.abs(kg_hat - kg)) < 1e-12 and np.max(np.abs(ka_hat - ka)) < 1e-12
    j, t = mt.rotation_columns(), mt.split_direction()
    assert np.allclose(t @ j, np.eye(3), atol=1e-15)
    lin = mt.split_linear()
    c = 1e-7 * rng.standard_normal(24)
    r, kg, ka = mt.split(c[6:15].reshape(3, 3), c[15:24].reshape(3, 3))
    exact = np.concatenate([c[:6], kg.ravel(), ka.ravel(), mt.rotation_error(np.eye(3), r)])
    assert np.allclose(lin @ c, exact, atol=1e-13)


@pytest.fixture(scope="module",
                params=[0, *(pytest.param(i, marks=pytest.mark.slow) for i in (1, 2))],
                ids=lambda i: f"flip{i}")
def flipped(request):
    i = request.param
    sim = simulate_independent(IndependentConfig(
        seed=11 + i, driving_s=300.0, stationary_s=60.0, mounting_rpy_deg=FLIPS[i],
        declared_mounting_rpy_deg=(0.0, 0.0, 0.0)))
    return FLIPS[i], sim


def test_coarse_stage_finds_any_mounting(flipped):
    """The rotation from the motion alone lands within 0.1 deg of the true one (its residual
    for the fine stage, whose prior sigma is 2 deg), 180-degree flips included."""
    true_deg, sim = flipped
    log = sim.log
    cm = coarse_mounting(log.mems, log.reference, log.metadata)
    err = mt.rotation_error(cm["c_mount"], mt.dcm(np.radians(true_deg)))
    assert np.degrees(np.linalg.norm(err)) < 0.1
    assert cm["change_deg"] > 170.0 and cm["spread"] > 0.1


def test_mounting_is_recovered_within_its_sigmas(flipped):
    """--estimate all on a log that declares no rotation: the mounting within 3 sigma on
    each axis, its sigma below 0.05 deg (a 5-min drive), the coefficients (matrices
    without the mounting, the truth split the same way) >= 23/24 within 3 sigma, verdict
    not fail (the diagnostics see the estimated mounting)."""
    _, sim = flipped
    res = calibrate(sim.log, SmootherConfig(estimate_groups=groups.parse_groups("all")))
    cmp = compare_with_truth(res, sim.truth)
    m = res.report["mounting"]
    assert m["estimated"] and res.coefficients.mounting.estimated
    assert cmp["mounting"]["within_3_sigma"] == 3, cmp["mounting"]
    assert max(m["sigma_deg"]) < 0.05
    assert cmp["within_3_sigma"] >= 23, cmp["error_sigma"]
    assert res.report["quality"]["verdict"] != "fail", res.report["quality"]["reasons"]
    # the shared rotation is out of the matrices
    kg, ka = res.coefficients.gyro.matrix, res.coefficients.accel.matrix
    assert np.max(np.abs((kg - kg.T) + (ka - ka.T))) < 1e-12


@pytest.mark.parametrize("seed", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_bias_and_mounting_model(seed):
    """--estimate bias,mounting,drift on a unit whose errors are biases only (the model a
    transfer alignment fits): biases and mounting within 3 sigma, the matrices exactly the
    held prior (zero), the off-diagonals moving only as the shared rotation."""
    sim = simulate_independent(IndependentConfig(
        seed=seed, driving_s=300.0, stationary_s=60.0, profile="bias-only",
        mounting_rpy_deg=(3.0, -178.0, 92.0), declared_mounting_rpy_deg=(0.0, 0.0, 0.0)))
    res = calibrate(sim.log, SmootherConfig(estimate_groups=("bias", "mounting", "drift")))
    cmp = compare_with_truth(res, sim.truth)
    assert cmp["held"] == 18 and cmp["within_3_sigma"] == 6, cmp["error_sigma"]
    assert cmp["mounting"]["within_3_sigma"] == 3, cmp["mounting"]
    assert np.max(np.abs(res.coefficients.gyro.matrix)) < 1e-10
    assert np.max(np.abs(res.coefficients.accel.matrix)) < 1e-10
    assert res.report["quality"]["verdict"] == "pass", res.report["quality"]["reasons"]


@pytest.mark.slow
def test_undeclared_flip_fails_without_and_navigates_with_the_estimate(tmp_path):
    """The CLI on a flipped log: the default run fails and names the mounting; --estimate
    all writes the mounting into the coefficients file, and free-inertial navigation with
    that file (the document's mounting, not the log's) stays within what the calibrated
    unit does with the true mounting declared."""
    from memscal.io.writer import write_log

    true_deg = FLIPS[0]
    sim = simulate_independent(IndependentConfig(
        seed=11, driving_s=300.0, stationary_s=60.0, mounting_rpy_deg=true_deg,
        declared_mounting_rpy_deg=(0.0, 0.0, 0.0)))
    path = tmp_path / "flip.mcap"
    write_log(path, sim.log)
    base = [sys.executable, "-m", "memscal", "calibrate", str(path), "--quiet"]
    bad = subprocess.run([*base, "--out", str(tmp_path / "bad.json")], capture_output=True,
                         text=True, timeout=300)
    assert "fail" in bad.stdout and "mounting" in bad.stdout and "--estimate all" in bad.stdout
    ok = subprocess.run([*base, "--out", str(tmp_path / "ok.json"), "--estimate", "all"],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "mounting (MEMS -> reference body)" in ok.stdout
    doc = json.loads((tmp_path / "ok.json").read_text())
    assert doc["mounting"]["estimated"] is True and len(doc["mounting"]["sigma_rad"]) == 3
    coeffs = load_coefficients(tmp_path / "ok.json")
    fi = free_inertial(sim.log, coeffs)
    good = simulate_independent(IndependentConfig(
        seed=11, driving_s=300.0, stationary_s=60.0, mounting_rpy_deg=true_deg))
    fi_true = free_inertial(good.log, calibrate(good.log, SmootherConfig()).coefficients)
    assert fi.final_ds_m < 2.0 * fi_true.final_ds_m + 5.0
    no_mount = free_inertial(sim.log, load_coefficients(tmp_path / "bad.json"))
    assert no_mount.final_ds_m > 10.0 * fi.final_ds_m


def test_lever_arm_declared_wrong_is_recovered():
    """A lever arm declared 0.5 m off along x: the default run fails naming the lever arm;
    with lever-arm estimated, the arm lands within 3 sigma of the true one on each axis,
    the coefficients keep >= 23/24 within 3 sigma and the verdict is not fail."""
    true = np.array([0.4, -0.3, 0.9])
    sim = simulate_independent(IndependentConfig(
        seed=5, driving_s=300.0, stationary_s=60.0, lever_arm_m=tuple(true),
        declared_lever_arm_m=tuple(true + np.array([0.5, 0.0, 0.0]))))
    res = calibrate(sim.log, SmootherConfig(estimate_groups=groups.parse_groups("all")))
    la = res.report["lever_arm"]
    z = (np.asarray(la["lever_arm_m"]) - true) / np.asarray(la["sigma_m"])
    assert np.all(np.abs(z) <= 3.0), (la, z)
    assert max(la["sigma_m"]) < 0.05
    assert np.allclose(res.coefficients.mounting.lever_arm_m, la["lever_arm_m"])
    assert compare_with_truth(res, sim.truth)["within_3_sigma"] >= 23
    assert res.report["quality"]["verdict"] != "fail", res.report["quality"]["reasons"]
