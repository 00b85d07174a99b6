"""A consumer MEMS unit nobody describes (no factory coefficients, no known model: the broad
prior of memscal.imu_models.UNKNOWN, zero mean) on an agile, handheld-like trajectory that
excites every axis: the coarse stage, the broad prior and the noise identified from the
log's standstill must bring it to consistent coefficients."""

from __future__ import annotations

import numpy as np
import pytest

from memscal.graph import SmootherConfig, calibrate
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import IndependentConfig, simulate_independent


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_consumer_unit_from_zero_prior(seed):
    """Gyro biases of ~0.5 deg/s, 1 % scale factors, 0.5 deg misalignments: >= 23 of 24
    coefficients within 3 sigma, NEES below the 99.9 % point of chi2(24) (51.2), verdict
    pass, the coarse stage within 0.01 deg/s of the true gyro biases."""
    sim = simulate_independent(IndependentConfig(
        seed=seed, profile="consumer", trajectory="agile", driving_s=600.0,
        stationary_s=60.0, factory_coefficients=False))
    res = calibrate(sim.log, SmootherConfig())
    assert res.report["prior_source"].startswith("unknown unit")
    coarse = np.asarray(res.report["coarse"]["gyro_bias_rad_s"])
    assert np.max(np.abs(coarse - sim.truth.gyro.bias)) < np.deg2rad(0.01)
    cmp = compare_with_truth(res, sim.truth)
    assert cmp["within_3_sigma"] >= 23
    assert cmp["nees"] < 51.2
    assert res.report["quality"]["verdict"] == "pass"
