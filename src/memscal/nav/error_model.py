"""The IMU error model of docs/coefficients.md applied to and removed from increments.

Model, sensor axes (FRD)::

    w_meas = (I + Kg) w_true + bg + bg_gm(t) + n_g,    f_meas = (I + Ka) f_true + ba + ...

Over a sample of length dt, increments integrate it:
``dtheta_meas = (I + Kg) dtheta_true + bg dt + int(bg_gm) dt + noise`` with white noise of
density N (rad/sqrt(s)) giving an increment error of std ``N sqrt(dt)`` (angle random walk);
likewise for velocity increments. First-order Gauss-Markov drift uses its exact discrete form
``b_k = exp(-A dt) b_(k-1) + sigma sqrt(1 - exp(-2 A dt)) w_k``.

Public names: apply_errors, correct, correct_increments, gauss_markov_series,
white_noise_increments.
"""

from __future__ import annotations

import numpy as np

from memscal.coefficients import CoefficientSet, GaussMarkov, SensorCoefficients
from memscal.io.records import ImuSamples
from memscal.nav import _kernels


def _sample_dt(time_s: np.ndarray, nominal_dt_s: float | None) -> np.ndarray:
    dt = np.empty_like(time_s)
    dt[1:] = np.diff(time_s)
    dt[0] = nominal_dt_s if nominal_dt_s is not None else (dt[1] if time_s.size > 1 else 0.0)
    return dt


def gauss_markov_series(gm: GaussMarkov, dt_s: float, n: int, rng: np.random.Generator,
                        start_stationary: bool = True) -> np.ndarray:
    """(n, 3) first-order Gauss-Markov samples at spacing dt_s (sensor units)."""
    phi = np.exp(-gm.A * dt_s)
    q_std = gm.sigma * np.sqrt(1.0 - phi**2)
    x0 = gm.sigma * rng.standard_normal(3) if start_stationary else np.zeros(3)
    # x0 is the state one step before the first sample
    return _kernels.gauss_markov_sequence(phi, q_std, x0, rng.standard_normal((n, 3)))


def white_noise_increments(density, dt_s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) increment noise of a white-noise density (unit/sqrt(s)): std = density sqrt(dt)."""
    density = np.asarray(density, dtype=float).reshape(1, 3)
    return rng.standard_normal((dt_s.size, 3)) * density * np.sqrt(dt_s)[:, None]


def _apply_one(true_inc: np.ndarray, sc: SensorCoefficients, dt: np.ndarray,
               rng: np.random.Generator | None, gm_on: bool, noise_on: bool):
    out = true_inc @ (np.eye(3) + sc.matrix).T + sc.bias[None, :] * dt[:, None]
    drift = None
    if gm_on and sc.gauss_markov is not None and rng is not None:
        # the drift varies slowly: its value at the sample times times dt integrates it
        drift = gauss_markov_series(sc.gauss_markov, float(np.median(dt)), dt.size, rng)
        out += drift * dt[:, None]
    if noise_on and sc.noise_density is not None and rng is not None:
        out += white_noise_increments(sc.noise_density, dt, rng)
    return out, drift


def apply_errors(true: ImuSamples, coeffs: CoefficientSet, rng: np.random.Generator | None,
                 nominal_dt_s: float | None = None, gauss_markov: bool = True,
                 white_noise: bool = True) -> tuple[ImuSamples, dict[str, np.ndarray]]:
    """Measured increments from true ones. Returns the samples and the drift series used
    ({'gyro_gm_rad_s': (N, 3), 'accel_gm_m_s2': (N, 3)} where generated)."""
    dt = _sample_dt(true.time_s, nominal_dt_s)
    dth, gdrift = _apply_one(true.dtheta_rad, coeffs.gyro, dt, rng, gauss_markov, white_noise)
    dv, adrift = _apply_one(true.dvel_m_s, coeffs.accel, dt, rng, gauss_markov, white_noise)
    drifts = {}
    if gdrift is not None:
        drifts["gyro_gm_rad_s"] = gdrift
    if adrift is not None:
        drifts["accel_gm_m_s2"] = adrift
    return ImuSamples(true.time_s.copy(), dth, dv, true.temperature_c, true.counter), drifts


def correct(inc: np.ndarray, bias, matrix: np.ndarray, dt_s) -> np.ndarray:
    """The model inverted for increments in sensor axes: ``(inc - bias dt) (I + K)^-T`` per
    row. inc (N, 3) or (3,) (rad or m/s); bias (3,) or (N, 3) (rad/s or m/s^2, drift
    included where given); matrix K (3, 3); dt_s scalar or (N,) s, each increment's span."""
    dt = np.asarray(dt_s, float)
    if dt.ndim == 1:
        dt = dt[:, None]
    return (inc - np.asarray(bias) * dt) @ np.linalg.inv(np.eye(3) + matrix).T


def correct_increments(meas: ImuSamples, coeffs: CoefficientSet,
                       nominal_dt_s: float | None = None,
                       gyro_drift_rad_s: np.ndarray | None = None,
                       accel_drift_m_s2: np.ndarray | None = None) -> ImuSamples:
    """Invert the systematic part of the model: ``true = (I + K)^-1 (meas - b dt)``.

    Optional per-sample drift estimates (N, 3) are removed together with the bias.
    """
    dt = _sample_dt(meas.time_s, nominal_dt_s)[:, None]

    def one(inc, sc: SensorCoefficients, drift):
        return correct(inc, sc.bias if drift is None else sc.bias + drift, sc.matrix, dt)

    return ImuSamples(meas.time_s.copy(), one(meas.dtheta_rad, coeffs.gyro, gyro_drift_rad_s),
                      one(meas.dvel_m_s, coeffs.accel, accel_drift_m_s2),
                      meas.temperature_c, meas.counter)
