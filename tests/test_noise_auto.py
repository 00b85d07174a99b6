"""Noise from the log itself: static spans found in the MEMS data (memscal.noise.static),
the noise model a log lacks identified from them (memscal.noise.auto), and what the
estimators then use."""

import functools
import subprocess
import sys

import numpy as np
import pytest

from memscal.noise.auto import fill_missing_noise, identify_noise, needs_noise
from memscal.noise.static import static_spans
from memscal.sim.independent import IndependentConfig, simulate_independent
from memscal.sim.profiles import DEG_SQRT_H

ARW = 0.05 * DEG_SQRT_H          # rad/sqrt(s): the independent-simulator unit


@functools.lru_cache(maxsize=2)
def _sim(seed=3):
    return simulate_independent(IndependentConfig(
        seed=seed, driving_s=600.0, stationary_s=300.0, gyro_noise_density=ARW,
        factory_noise=False))


def test_static_spans_stop_before_the_motion_starts():
    """The standing start is found from the MEMS data (the reference speed agrees); it ends
    at least a second before the car moves, where the reference's 0.3 m/s speed rule came
    1.5 s too late."""
    sim = _sim()
    m, ref = sim.log.mems, sim.log.reference
    speed = np.hypot(ref.vel_ned_m_s[:, 0], ref.vel_ned_m_s[:, 1])
    spans = static_spans(m.time_s, m.dtheta_rad, m.dvel_m_s, 0.005, ref.time_s, speed)
    a, b = spans[0]
    assert a <= 2.0 and 290.0 <= b <= 299.0
    # and from the MEMS alone, without the reference
    alone = static_spans(m.time_s, m.dtheta_rad, m.dvel_m_s, 0.005)
    assert alone[0][1] <= 299.0 and alone[0][1] - alone[0][0] > 280.0
    # stops while driving are static too, none of them overlaps motion
    moving = speed > 0.05
    for a, b in spans:
        inside = (ref.time_s >= a) & (ref.time_s <= b)
        assert not np.any(moving & inside)


def test_noise_identified_from_the_standing_start():
    sim = _sim()
    assert needs_noise(None, sim.log.metadata)
    noise = identify_noise(sim.log.mems, sim.log.reference, 200.0)
    assert noise["gyro_noise_density"] == pytest.approx(np.full(3, ARW), rel=0.1)
    vrw = sim.truth.accel.noise_density
    assert noise["accel_noise_density"] == pytest.approx(vrw, rel=0.1)
    factory, meta, report = fill_missing_noise(None, sim.log.metadata, noise)
    assert factory is None and "identified from the static span" in report["source"]
    assert report["identified"]["filled"][:2] == ["gyro.noise_density", "accel.noise_density"]
    assert not needs_noise(None, meta)


def test_the_estimators_use_the_identified_noise():
    from memscal.ekf import EkfConfig, run_ekf
    from memscal.graph import SmootherConfig, calibrate

    sim = _sim()
    res = calibrate(sim.log, SmootherConfig())
    nm = res.report["noise_model"]
    assert "identified" in nm["source"]
    assert nm["gyro_noise_density_rad_sqrt_s"] == pytest.approx(ARW, rel=0.1)
    ekf = run_ekf(sim.log, EkfConfig())
    assert "identified" in ekf.report["noise_model"]["source"]
    assert ekf.coefficients.gyro.noise_density == pytest.approx(np.full(3, ARW), rel=0.1)


def test_noise_command_default_span_is_the_static_one(tmp_path):
    import json

    from memscal.io.writer import write_log

    sim = _sim()
    path = tmp_path / "d.mcap"
    write_log(path, sim.log)
    proc = subprocess.run([sys.executable, "-m", "memscal", "noise", str(path), "--out",
                           str(tmp_path / "n.json"), "--json"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    a, b = doc["span_s"]
    assert a < 2.0 and 290.0 < b < 299.0
    assert doc["gyro_arw_deg_sqrt_h"] == pytest.approx([0.05] * 3, rel=0.1)


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_noise_from_the_residuals_without_a_standstill(seed):
    """A drone-like log that never stands still and names no noise: the static search finds
    nothing, the defaults (1e-4 rad/sqrt(s), 7x the true ARW) are moved by the variance-
    component rounds of the IMU factors to within 30 % of the true gyro ARW, and the
    coefficients' sigmas hold (>= 23/24 within 3 sigma, NEES below the 99.9 % point of
    chi2(24), 51.2; with the defaults kept it was ~10, pessimistic)."""
    from memscal.graph import SmootherConfig, calibrate
    from memscal.graph.result import compare_with_truth

    sim = simulate_independent(IndependentConfig(
        seed=seed, trajectory="agile", driving_s=600.0, stationary_s=0.5,
        gyro_noise_density=ARW, factory_noise=False, reference_imu=None))
    res = calibrate(sim.log, SmootherConfig())
    nm = res.report["noise_model"]
    assert nm["source"] == "configuration defaults" and nm["from_residuals"]["adapted"]
    assert abs(nm["gyro_noise_density_rad_sqrt_s"] / ARW - 1.0) < 0.3, nm
    cmp = compare_with_truth(res, sim.truth)
    assert cmp["within_3_sigma"] >= 23 and cmp["nees"] < 51.2, cmp["error_sigma"]
