"""Chosen parameter sets (calibrate --estimate GROUPS), auto-holding of inseparable pairs, and
the priors of units named by their IMU model (memscal.graph.groups, memscal.imu_models)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from memscal import imu_models
from memscal.errors import MemscalError
from memscal.graph import SmootherConfig, calibrate, groups
from memscal.graph import factors as fx
from memscal.graph.prior import CalibrationPrior
from memscal.io.records import LogMetadata
from memscal.sim.independent import IndependentConfig, simulate_independent


def test_parse_groups_refuses_what_is_not_a_group():
    assert groups.parse_groups("bias, Misalignment") == ("bias", "misalignment")
    with pytest.raises(MemscalError, match=r"unknown group 'biass'.*bias, scale"):
        groups.parse_groups("biass")
    assert groups.parse_groups("all,bias") == groups.GROUPS


@pytest.fixture(scope="module")
def drive():
    return simulate_independent(IndependentConfig(seed=3, driving_s=300.0, stationary_s=60.0))


def test_held_groups_keep_their_prior(drive):
    """--estimate bias,misalignment: the scale factors and the time offset stay at the prior
    mean with the held sigma; the report lists exactly them; the biases are estimated (their
    posterior sigma well below the prior's)."""
    res = calibrate(drive.log, SmootherConfig(estimate_groups=("bias", "misalignment")))
    diag = [fx.SL_KG.start + 4 * i for i in range(3)] + [fx.SL_KA.start + 4 * i for i in range(3)]
    held = res.report["estimated"]["held_at_prior"]
    assert held == [fx.C_NAMES[i] for i in diag] + ["time_offset_s"]
    prior = CalibrationPrior.from_sources(drive.log.metadata, None, SmootherConfig())
    assert np.all(np.abs(res.calibration[diag] - prior.mean[diag])
                  <= 5 * groups.HELD_FRACTION * prior.sigma[diag])
    assert np.all(res.sigma[diag] <= 1.01 * groups.HELD_FRACTION * prior.sigma[diag])
    assert np.all(res.sigma[:6] < 0.5 * prior.sigma[:6])


def test_gravity_column_is_reported_and_auto_held(drive):
    """A car drive cannot separate an accelerometer's bias from its gravity column
    (accel.matrix[i][2]): the pairs are reported beyond the 0.95 limit; --auto-hold holds
    exactly those matrix elements at the prior and keeps the sigmas before holding."""
    full = calibrate(drive.log, SmootherConfig())
    pairs = {(p["bias"], p["matrix"]) for p in full.report["observability"]["correlated_pairs"]}
    assert ("accel.bias[2]", "accel.matrix[2][2]") in pairs
    held = calibrate(drive.log, SmootherConfig(auto_hold=True))
    est = held.report["estimated"]
    assert sorted(est["held_at_prior"]) == sorted({m for _, m in pairs})
    assert est["sigma_before_holding"]["accel.bias[2]"] == pytest.approx(full.sigma[5],
                                                                          rel=1e-3)
    k = fx.C_NAMES.index("accel.matrix[2][2]")
    assert abs(held.calibration[k]) < 1e-9
    # the z bias now carries the column's share: its sigma shrinks by far
    assert held.sigma[5] < 0.3 * full.sigma[5]


def test_cli_refuses_an_unknown_group(drive, tmp_path):
    from memscal.io.writer import write_log

    path = tmp_path / "d.mcap"
    write_log(path, drive.log)
    proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(path), "--out",
                           str(tmp_path / "r.json"), "--estimate", "bias,leverarm", "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unknown group 'leverarm'" in proc.stderr and "lever-arm" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("name, model", [("ADIS16488A", "adis16488"),
                                         ("ICM-42688-P", "icm42688"),
                                         ("Xsens MTi-680G", "xsens-mti"),
                                         ("bmi088", "bmi088")])
def test_a_named_part_gets_its_data_sheet_prior(name, model):
    """A log without factory coefficients that names its IMU gets the part's data-sheet
    sigmas (and noise); one naming nothing known gets the broad prior of an unknown unit
    (1 deg/s, 30 mg, 2 %)."""
    meta = LogMetadata(unit_serial="U1", imu_model=name, mems_rate_hz=200.0)
    prior = CalibrationPrior.from_sources(meta, None, SmootherConfig())
    p = imu_models.MODELS[model]
    assert model in prior.source
    assert prior.sigma[0] == pytest.approx(p.gyro.bias_sigma)
    assert prior.sigma[3] == pytest.approx(p.accel.bias_sigma)
    assert prior.gyro_noise == pytest.approx(p.gyro.noise_density)
    unknown = CalibrationPrior.from_sources(LogMetadata("U2", "XYZ-1", 200.0),
                                            None, SmootherConfig())
    assert "unknown unit" in unknown.source
    assert unknown.sigma[0] == pytest.approx(np.deg2rad(1.0))
    assert unknown.sigma[3] == pytest.approx(30 * 9.80665e-3)
    assert unknown.sigma[fx.SL_KA.start] == pytest.approx(0.02)
