"""Sensor profiles of the simulator: distributions from which a simulated unit's true
coefficients are drawn (1-sigma per element), plus its drift and noise model. SI units inside;
the table in docs/simulator.md gives them in the units of datasheets.

Profiles and where their numbers come from:
- ``gkv10``: a raw GKV-10-class MEMS unit before any calibration. Gyro drifts ~10 deg/h as the
  seed paper reports for the uncalibrated GKV-10 (Chernodarov et al. 2022, table in sec. IV);
  scale factors and misalignments of an uncalibrated industrial MEMS triad (0.3 %, ~0.2 deg).
- ``gkv10-bench``: the same unit after factory bench calibration: residual gyro drift
  ~0.4 deg/h (the paper's bench-only result, > 40 km/h), residual scale factors ~200 ppm and
  misalignments ~40 arcsec. Both gkv10 profiles share the unit's random part: a gyro whose
  bias is stable to 0.4 deg/h is a high-end MEMS gyro: angle random walk 0.01 deg/sqrt(h)
  and in-run Gauss-Markov drift of 0.02 deg/h (tau 600 s); accelerometer 0.02 mg in-run,
  0.03 m/s/sqrt(h).
- the data-sheet profiles of memscal.imu_models (``adis16448``, ``adis16465``, ``adis16488``,
  ``bmi088``, ``icm42688``, ``stim300``, ``xsens-mti``, ``consumer``): the same numbers the
  calibration prior takes for a log that names the part (data-sheet values read as 1-sigma;
  the in-run stability B as Gauss-Markov with sigma = B).
- ``bias-only``: biases (20 deg/h, 2 mg), drift and noise, no scale or misalignment errors:
  the unit that a bias + mounting model (``calibrate --estimate bias,mounting``) describes
  exactly.
- ``ideal``: no errors at all.
The reference INS/GNSS (``REFERENCE``) is navigation grade, like the paper's BINS-500NS
(dS <= 11 m per hour in inertial-satellite mode).

Public names: SensorProfile, UnitProfile, PROFILES, REFERENCE, ReferenceProfile, draw_truth,
factory_prior, DEG_H, DEG_SQRT_H, MG.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.coefficients import CoefficientSet, GaussMarkov, SensorCoefficients
from memscal.imu_models import (  # noqa: F401  (re-exported: the simulator's vocabulary)
    MODELS,
    SensorProfile,
    UnitProfile,
    factory_prior,
)
from memscal.units import ARCSEC, DEG_H, DEG_SQRT_H, M_S_SQRT_H, MG


@dataclass(frozen=True)
class ReferenceProfile:
    """Navigation-grade reference INS/GNSS: Gauss-Markov output errors and its own IMU."""

    pos_sigma_m: tuple[float, float, float] = (0.5, 0.5, 1.0)
    pos_tau_s: float = 300.0
    vel_sigma_m_s: tuple[float, float, float] = (0.005, 0.005, 0.008)
    vel_tau_s: float = 60.0
    att_sigma_rad: tuple[float, float, float] = (5e-5, 5e-5, 2e-4)   # roll, pitch, heading
    att_tau_s: float = 300.0
    imu_gyro_bias_rad_s: float = 0.01 * DEG_H
    imu_gyro_arw: float = 0.002 * DEG_SQRT_H
    imu_accel_bias_m_s2: float = 0.02 * MG
    imu_accel_vrw: float = 0.005 * M_S_SQRT_H
    gnss_pos_sigma_m: tuple[float, float, float] = (1.0, 1.0, 2.0)
    gnss_vel_sigma_m_s: float = 0.05


REFERENCE = ReferenceProfile()

PROFILES: dict[str, UnitProfile] = {
    "gkv10": UnitProfile(
        "gkv10", "GKV-10 (simulated, uncalibrated)",
        gyro=SensorProfile(10.0 * DEG_H, 3e-3, 3e-3, 0.02 * DEG_H, 600.0, 0.01 * DEG_SQRT_H),
        accel=SensorProfile(5.0 * MG, 3e-3, 2e-3, 0.02 * MG, 600.0, 0.03 * M_S_SQRT_H),
        description="raw MEMS, gyro drift ~10 deg/h (seed paper, uncalibrated GKV-10)"),
    "gkv10-bench": UnitProfile(
        "gkv10-bench", "GKV-10 (simulated, after factory bench calibration)",
        gyro=SensorProfile(0.4 * DEG_H, 2e-4, 40 * ARCSEC, 0.02 * DEG_H, 600.0,
                           0.01 * DEG_SQRT_H),
        accel=SensorProfile(0.5 * MG, 3e-4, 40 * ARCSEC, 0.02 * MG, 600.0,
                            0.03 * M_S_SQRT_H),
        description="GKV-10 after bench calibration: ~0.4 deg/h residual drift (seed paper)"),
    "bias-only": UnitProfile(
        "bias-only", "MEMS with biases only (simulated)",
        gyro=SensorProfile(20.0 * DEG_H, 0.0, 0.0, 0.02 * DEG_H, 600.0, 0.05 * DEG_SQRT_H),
        accel=SensorProfile(2.0 * MG, 0.0, 0.0, 0.02 * MG, 600.0, 0.05 * M_S_SQRT_H),
        description="biases, drift and noise, no scale or misalignment errors: the unit a "
                    "bias + mounting model describes exactly"),
    "ideal": UnitProfile(
        "ideal", "ideal IMU",
        gyro=SensorProfile(0.0, 0.0, 0.0, 0.0, 300.0, 0.0),
        accel=SensorProfile(0.0, 0.0, 0.0, 0.0, 300.0, 0.0),
        description="no errors: checks that simulation and mechanization agree"),
    # the data-sheet profiles of memscal.imu_models (the estimators' priors for named parts)
    **MODELS,
}


def _draw_triad(p: SensorProfile, rng: np.random.Generator) -> SensorCoefficients:
    bias = p.bias_sigma * rng.standard_normal(3)
    k = p.misalignment_sigma * rng.standard_normal((3, 3))
    k[np.diag_indices(3)] = p.scale_sigma * rng.standard_normal(3)
    gm = None
    if p.gm_sigma > 0.0:
        gm = GaussMarkov.from_sigma_tau(p.gm_sigma, p.gm_tau_s)
    noise = np.full(3, p.noise_density) if p.noise_density > 0.0 else None
    return SensorCoefficients(bias=bias, matrix=k, gauss_markov=gm, noise_density=noise)


def draw_truth(profile: UnitProfile, rng: np.random.Generator,
               unit_serial: str = "SIM-0001") -> CoefficientSet:
    """The true coefficients of one simulated unit, drawn from the profile."""
    return CoefficientSet(gyro=_draw_triad(profile.gyro, rng),
                          accel=_draw_triad(profile.accel, rng), unit_serial=unit_serial,
                          imu_model=profile.imu_model, source_kind="truth",
                          source_detail=f"memscal simulator, profile {profile.name}")
