"""IMU model profiles: what a part's data sheet says of its errors, as 1-sigma per element,
for the calibration prior when a log names its IMU model and brings no factory file, and for
the simulator (memscal.sim.profiles draws units from the same profiles). SI units inside.

Data-sheet values are typical or maximum figures read as 1-sigma: the initial (turn-on)
bias error as the bias sigma, the sensitivity error as the scale-factor sigma, the
axis-to-axis misalignment (or cross-axis sensitivity) as the misalignment sigma, the in-run
bias stability B as a Gauss-Markov drift of sigma B (tau as listed), the rate and
acceleration noise densities (deg/s/sqrt(Hz) = deg/sqrt(s), ug/sqrt(Hz)) as white noise. They
describe a class of part, not a unit: a factory file of the unit itself, or a bench
calibration, is better whenever it exists; where a part's data sheet gives no figure the
entry uses a value typical of its class (said in its description).

``UNKNOWN`` is the prior of a unit nobody describes: broad enough for consumer MEMS
(biases of degrees per second and tens of mg, 2 % scale, 1 deg misalignment).

Public names: SensorProfile, UnitProfile, MODELS, UNKNOWN, lookup, factory_prior and the
unit constants DEG_H, DEG_S, DEG_SQRT_H, MG, UG, M_S_SQRT_H, ARCSEC.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from memscal.coefficients import CoefficientSet, GaussMarkov, SensorCoefficients
from memscal.units import ARCSEC, DEG_H, DEG_S, DEG_SQRT_H, M_S_SQRT_H, MG, UG  # noqa: F401


@dataclass(frozen=True)
class SensorProfile:
    """One triad, SI: bias sigma (rad/s or m/s^2), scale-factor and misalignment sigma (1),
    Gauss-Markov sigma (sensor unit) and correlation time (s), white-noise density."""

    bias_sigma: float
    scale_sigma: float
    misalignment_sigma: float
    gm_sigma: float
    gm_tau_s: float
    noise_density: float


@dataclass(frozen=True)
class UnitProfile:
    name: str
    imu_model: str
    gyro: SensorProfile
    accel: SensorProfile
    description: str
    #: regular expression matched against a log's imu_model (lower case, without spaces,
    #: '-' and '_'); empty: never matched
    pattern: str = ""


def _g(bias_deg_s, scale, mis_deg, instab_deg_h, tau_s, noise_deg_sqrt_s) -> SensorProfile:
    return SensorProfile(bias_deg_s * DEG_S, scale, np.deg2rad(mis_deg), instab_deg_h * DEG_H,
                         tau_s, noise_deg_sqrt_s * DEG_S)


def _a(bias_mg, scale, mis_deg, instab_ug, tau_s, noise_ug_sqrt_hz) -> SensorProfile:
    return SensorProfile(bias_mg * MG, scale, np.deg2rad(mis_deg), instab_ug * UG, tau_s,
                         noise_ug_sqrt_hz * UG)


MODELS: dict[str, UnitProfile] = {p.name: p for p in (
    UnitProfile("adis16448", "ADIS16448", _g(0.5, 1e-2, 0.05, 14.5, 300.0, 0.66 / 60.0),
                _a(10.0, 1e-2, 0.05, 250.0, 300.0, 0.11 / 60.0 / UG),
                "Analog Devices ADIS16448: gyro 14.5 deg/h in-run, 0.66 deg/sqrt(h); accel "
                "0.25 mg in-run, 0.11 m/s/sqrt(h); initial bias and sensitivity class values",
                r"adis16448"),
    UnitProfile("adis16465", "ADIS16465", _g(0.2, 1e-3, 0.05, 2.0, 300.0, 0.15 / 60.0),
                _a(4.0, 1e-3, 0.035, 3.6, 300.0, 0.012 / 60.0 / UG),
                "Analog Devices ADIS16465: gyro 2 deg/h in-run, 0.15 deg/sqrt(h); accel 3.6 ug "
                "in-run, 0.012 m/s/sqrt(h)", r"adis16465"),
    UnitProfile("adis16488", "ADIS16488A (simulated from datasheet typicals)",
                _g(0.2, 5e-3, 0.05, 5.1, 300.0, 0.26 / 60.0),
                _a(16.0, 5e-3, 0.035, 100.0, 300.0, 0.029 / 60.0 / UG),
                "ADIS16488A datasheet typical values read as 1-sigma (table 1: gyro in-run "
                "5.1 deg/h, 0.26 deg/sqrt(h), initial bias 0.2 deg/s, misalignment 0.05 deg; "
                "accel in-run 0.1 mg, 0.029 m/s/sqrt(h), initial bias 16 mg, 0.035 deg)",
                r"adis16488"),
    UnitProfile("bmi088", "BMI088", _g(1.0, 1e-2, 0.6, 10.0, 100.0, 0.014),
                _a(20.0, 5e-3, 0.6, 100.0, 100.0, 175.0),
                "Bosch BMI088: gyro zero-rate offset 1 deg/s, 0.014 deg/s/sqrt(Hz), sensitivity "
                "1 %, cross-axis 1 %; accel offset 20 mg, 175 ug/sqrt(Hz); in-run stability a "
                "consumer class value", r"bmi088"),
    UnitProfile("icm42688", "ICM-42688-P", _g(0.5, 5e-3, 0.6, 5.0, 100.0, 0.0028),
                _a(20.0, 5e-3, 0.6, 50.0, 100.0, 70.0),
                "TDK InvenSense ICM-42688-P: gyro offset 0.5 deg/s, 0.0028 deg/s/sqrt(Hz), "
                "sensitivity 0.5 %, cross-axis 1 %; accel offset 20 mg, 70 ug/sqrt(Hz); in-run "
                "stability a consumer class value", r"icm42688"),
    UnitProfile("stim300", "STIM300", _g(20.0 / 3600.0, 5e-4, 0.06, 0.3, 600.0, 0.15 / 60.0),
                _a(2.0, 3e-4, 0.06, 50.0, 600.0, 0.07 / 60.0 / UG),
                "Safran Sensonor STIM300: gyro 0.3 deg/h in-run, 0.15 deg/sqrt(h); accel (10 g) "
                "0.05 mg in-run, 0.07 m/s/sqrt(h); bias error and alignment class values",
                r"stim300"),
    UnitProfile("xsens-mti", "Xsens MTi (600/300 class)", _g(0.2, 5e-4, 0.05, 8.0, 300.0, 0.007),
                _a(5.0, 5e-4, 0.05, 15.0, 300.0, 60.0),
                "Xsens MTi-600/300 class: gyro 8 deg/h in-run, 0.007 deg/s/sqrt(Hz); accel "
                "15 ug in-run, 60 ug/sqrt(Hz)", r"xsens|mti\d"),
    UnitProfile("consumer", "consumer-grade MEMS (simulated)",
                _g(0.5, 1e-2, 0.5, 10.0, 100.0, 0.25 / 60.0),
                _a(20.0, 1e-2, 0.5, 100.0, 100.0, 170.0),
                "a consumer MEMS unit: gyro bias 0.5 deg/s, 1 % scale, 0.5 deg misalignment, "
                "0.25 deg/sqrt(h); accel bias 20 mg, 170 ug/sqrt(Hz)"),
)}

#: The prior of a unit that nothing describes (no factory file, no known model).
UNKNOWN = UnitProfile("unknown", "unknown MEMS unit", _g(1.0, 2e-2, 1.0, 10.0, 300.0, 0.0),
                      _a(30.0, 2e-2, 1.0, 100.0, 300.0, 0.0),
                      "broad enough for consumer MEMS: gyro bias 1 deg/s, accel bias 30 mg, "
                      "2 % scale, 1 deg misalignment, in-run drift 10 deg/h and 0.1 mg "
                      "(tau 300 s); white noise from the log or the configuration")


def lookup(imu_model: str) -> UnitProfile | None:
    """The profile whose pattern matches a log's imu_model (case, spaces, '-', '_' ignored),
    or None."""
    key = re.sub(r"[\s_\-]", "", (imu_model or "").lower())
    for p in MODELS.values():
        if p.pattern and re.search(p.pattern, key):
            return p
    return None


def factory_prior(profile: UnitProfile, unit_serial: str = "SIM-0001") -> CoefficientSet:
    """What a profile says of a unit: zero coefficients (the data are taken as corrected by
    whatever the maker applied) with the profile's 1-sigma as uncertainty, and its drift and
    noise model (absent where the profile has none)."""

    def triad(p: SensorProfile) -> SensorCoefficients:
        ms = np.full((3, 3), p.misalignment_sigma)
        ms[np.diag_indices(3)] = p.scale_sigma
        return SensorCoefficients(
            bias_sigma=np.full(3, p.bias_sigma), matrix_sigma=ms,
            gauss_markov=GaussMarkov.from_sigma_tau(p.gm_sigma, p.gm_tau_s)
            if p.gm_sigma > 0 else None,
            noise_density=np.full(3, p.noise_density) if p.noise_density > 0 else None)

    return CoefficientSet(gyro=triad(profile.gyro), accel=triad(profile.accel),
                          unit_serial=unit_serial, imu_model=profile.imu_model,
                          source_kind="factory",
                          source_detail=f"IMU model profile {profile.name} (data sheet)")
