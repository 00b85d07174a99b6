"""The prior of the dynamic calibration: factory coefficients and their uncertainty, the
drift (Gauss-Markov) and noise model of the unit.

Sources, in order (prior_document): a factory coefficients file given by the user (the MEMS
data are raw: the prior mean is that file's coefficients), else the log's
``factory_coefficients`` (already applied by the unit: the prior mean is zero and the file's
sigmas are the uncertainty of what remains), else the data-sheet profile of the log's
``imu_model`` (memscal.imu_models, mean zero), else the configuration's defaults, broad
enough for a consumer MEMS unit nobody describes (memscal.imu_models.UNKNOWN).

Public names: CalibrationPrior, prior_document.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal import imu_models
from memscal.coefficients import CoefficientSet, SensorCoefficients
from memscal.graph import factors as fx
from memscal.graph import groups
from memscal.io.records import LogMetadata

#: A document with bias sigmas but no drift model gets a Gauss-Markov drift of at most this
#: fraction of them. In the data sheets of memscal.imu_models the in-run stability is 1/20
#: (GKV-10 after bench calibration: 0.02 of 0.4 deg/h) to 1/360 (BMI088: 10 deg/h of
#: 1 deg/s) of the turn-on bias, accelerometers 1/25 to 1/200; 1/10 keeps a margin of 2 over
#: the tightest. (The bias sigma itself as the cap made a 1-h gyro-bias sigma 3x the ARW
#: floor and its error 1.5x; the fixed 0.2 deg/h before it, 1.85x and 0.8x.)
DRIFT_PER_BIAS = 0.1


def prior_document(factory: CoefficientSet | None, meta: LogMetadata
                   ) -> tuple[CoefficientSet | None, bool, str]:
    """(document, its coefficients are the prior mean, source) of the prior, in order: a
    factory file of raw data; the log's factory coefficients (applied: mean zero); the
    data-sheet profile of the log's imu_model (memscal.imu_models: mean zero); None, an
    unknown unit (the configuration's broad defaults)."""
    from memscal.noise.auto import IDENTIFIED_KIND

    if factory is not None and factory.source_kind == IDENTIFIED_KIND:
        return factory, False, f"{factory.source_detail}; noise identified from the log"
    if factory is not None:
        detail = factory.source_detail or "factory file"
        return factory, True, f"factory file (data raw): {detail}"
    if meta.factory_coefficients is not None:
        return (CoefficientSet.from_json(meta.factory_coefficients,
                                         origin="log metadata factory_coefficients"),
                False, "log metadata (factory applied)")
    profile = imu_models.lookup(meta.imu_model)
    if profile is not None:
        return (imu_models.factory_prior(profile, meta.unit_serial), False,
                f"IMU model profile {profile.name} (data sheet: {profile.description})")
    return None, False, "unknown unit: the configuration's broad defaults " \
                        "(memscal.imu_models.UNKNOWN)"


@dataclass
class CalibrationPrior:
    mean: np.ndarray              # (25,) C: calibration and time offset (factors.C_NAMES)
    sigma: np.ndarray             # (25,)
    gm_sigma: np.ndarray          # (6,) [accel m/s^2, gyro rad/s] steady-state drift sigma
    gm_a_accel: np.ndarray        # (3,) 1/s
    gm_a_gyro: np.ndarray         # (3,) 1/s
    gyro_noise: float             # rad/sqrt(s)
    accel_noise: float            # m/s/sqrt(s)
    integration_sigma: float      # m/sqrt(s), position integration of the preintegration
    source: str
    applied: CoefficientSet | None
    held: list[str]               # elements of C held at the prior (memscal.graph.groups)
    gm_from_defaults: tuple[bool, bool]   # (accel, gyro) drift model from the defaults
    #: sigma (rad) of the mounting's small rotation (memscal.mounting) when it is estimated:
    #: the prior covariance gains mount_sigma_rad^2 J J^T, J = rotation_columns()
    mount_sigma_rad: float = 0.0
    #: (gyro, accel) white noise density from the configuration's defaults (no document
    #: and no standstill of the log gave it)
    noise_from_defaults: tuple[bool, bool] = (False, False)

    def covariance(self) -> np.ndarray:
        """(25, 25) prior covariance of C: the independent elements' sigmas, plus the
        mounting rotation shared by both matrices' off-diagonals when it is estimated (for
        reports; the graph takes it as two factors, memscal.graph.factors.calibration_prior)."""
        from memscal.mounting import rotation_columns

        cov = np.diag(self.sigma**2)
        if self.mount_sigma_rad > 0:
            j = rotation_columns()
            cov[:fx.CAL_DIM, :fx.CAL_DIM] += self.mount_sigma_rad**2 * j @ j.T
        return cov

    def marginal_sigma(self) -> np.ndarray:
        """(25,) sqrt of the prior covariance's diagonal."""
        return np.sqrt(np.diag(self.covariance()))

    def hold(self, index: int) -> None:
        """Hold element ``index`` of C at its prior mean from now on."""
        self.sigma[index] *= groups.HELD_FRACTION
        self.held.append(fx.C_NAMES[index])

    @classmethod
    def from_sources(cls, meta: LogMetadata, factory: CoefficientSet | None, cfg):
        doc, mean_from_doc, source = prior_document(factory, meta)
        applied = doc if source.startswith("log metadata") else None

        def sens(s: SensorCoefficients | None, bias_default, k_default):
            if s is None:
                return (np.zeros(3), np.zeros((3, 3)), np.full(3, bias_default),
                        np.full((3, 3), k_default))
            bias = s.bias if mean_from_doc else np.zeros(3)
            mat = s.matrix if mean_from_doc else np.zeros((3, 3))
            bs = s.bias_sigma if s.bias_sigma is not None else np.full(3, bias_default)
            ms = s.matrix_sigma if s.matrix_sigma is not None else np.full((3, 3), k_default)
            return bias, mat, bs, ms

        g = sens(doc.gyro if doc else None, cfg.default_gyro_bias_sigma_rad_s,
                 cfg.default_matrix_sigma)
        a = sens(doc.accel if doc else None, cfg.default_accel_bias_sigma_m_s2,
                 cfg.default_matrix_sigma)
        # the time offset's residual on top of the declared one: zero mean; a prior broad
        # enough for host-stamped logs, or held (a tiny sigma) when it is not estimated
        tau_sigma = cfg.time_offset_sigma_s if cfg.estimate_time_offset else 1e-9
        mean = np.concatenate([g[0], a[0], g[1].ravel(), a[1].ravel(), [0.0]])
        sigma = np.concatenate([g[2], a[2], g[3].ravel(), a[3].ravel(), [tau_sigma]])
        held, drift_held = groups.held_elements(cfg.estimate_groups)
        sigma[held] *= groups.HELD_FRACTION
        sigma = np.maximum(sigma, 1e-12)   # an 'exact' prior still needs a finite sigma

        def gm(s: SensorCoefficients | None, sig_default):
            if s is not None and s.gauss_markov is not None:
                return np.maximum(s.gauss_markov.sigma, 1e-12), s.gauss_markov.A, False
            # no drift model: the default's (a consumer unit's), but no larger than
            # DRIFT_PER_BIAS of the document's own bias sigma
            sig = np.full(3, sig_default)
            if s is not None and s.bias_sigma is not None:
                sig = np.minimum(sig, DRIFT_PER_BIAS * np.asarray(s.bias_sigma, float))
            return sig, np.full(3, 1.0 / cfg.default_gm_tau_s), True

        gs, ga, g_def = gm(doc.gyro if doc else None, cfg.default_gyro_gm_sigma_rad_s)
        as_, aa, a_def = gm(doc.accel if doc else None, cfg.default_accel_gm_sigma_m_s2)

        def noise(s: SensorCoefficients | None, default):
            if s is not None and s.noise_density is not None:
                return float(np.max(s.noise_density)), False
            return default, True

        gn, gn_def = noise(doc.gyro if doc else None, cfg.default_gyro_noise_rad_sqrt_s)
        an, an_def = noise(doc.accel if doc else None, cfg.default_accel_noise_m_s_sqrt_s)
        gm_sigma = np.concatenate([as_, gs]) * (1e-3 if drift_held else 1.0)
        from memscal.mounting import MOUNT_PRIOR_SIGMA_RAD

        mount = MOUNT_PRIOR_SIGMA_RAD if "mounting" in (cfg.estimate_groups or ()) else 0.0
        return cls(mean, sigma, gm_sigma, aa, ga, max(gn, 1e-8),
                   max(an, 1e-6), 1e-3, source, applied, [fx.C_NAMES[i] for i in held],
                   (a_def, g_def), mount, (gn_def, an_def))

    def names(self) -> list[str]:
        return list(fx.C_NAMES)
