"""Settings of the dynamic-calibration smoother (memscal.graph). SI units.

Public names: SmootherConfig, ADAPT_CHOICES, tuning_fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from memscal import reference_model as REF
from memscal.imu_models import UNKNOWN

#: Values of the adapt_reference_errors option (CLI, job options) and their field values.
ADAPT_CHOICES = {"auto": "auto", "always": True, "never": False}


def tuning_fields(options: dict) -> dict:
    """SmootherConfig fields of the self-tuning job options (estimate_groups: 'bias,scale',
    auto_hold, adapt_reference_errors: auto | always | never, adapt_drift, vehicle: car,
    nhc_point_m: [x, y, z]); absent options are left out."""
    from memscal.graph.groups import parse_groups

    out = {}
    if "estimate_groups" in options:
        out["estimate_groups"] = parse_groups(options["estimate_groups"])
    if "auto_hold" in options:
        out["auto_hold"] = bool(options["auto_hold"])
    if "adapt_reference_errors" in options:
        out["adapt_reference_errors"] = ADAPT_CHOICES[options["adapt_reference_errors"]]
    if "adapt_drift" in options:
        out["adapt_drift"] = bool(options["adapt_drift"])
    if options.get("vehicle") is not None:
        out["vehicle"] = str(options["vehicle"])
    if options.get("nhc_point_m") is not None:
        out["nhc_point_m"] = tuple(float(x) for x in options["nhc_point_m"])
    return out


@dataclass
class SmootherConfig:
    """What the smoother uses and how it solves.

    Keyframes every ``keyframe_dt_s``; every ``chunk_keyframes`` keyframes the chunk is
    eliminated onto the globals and its last keyframes while the log streams in
    (memscal.graph.elimination), each chunk preintegrated with the estimate so far;
    up to ``outer_iterations`` re-preintegrations of the whole log with the current
    coefficients follow (the final full relinearization), ending when a pass moved no
    calibration variable by more than ``convergence_sigma`` of its sigma. Convergence is
    quadratic, each pass leaving ~0.02 x (its move)^2: on a 1-hour drive the first pass
    moved 0.049 sigma and the next 5e-5 sigma, on a 12-minute one 0.10 and 2e-4 sigma; a
    pass that moved 0.3 sigma leaves its result ~0.002 sigma from the fixed point.

    Reference factors: the reference's errors are ``reference``, a memscal.reference_model.
    ReferenceErrorModel (the type and defaults the filter shares): per family first-order
    Gauss-Markov with its reported sigmas (else the family's ``default_sigma``) times
    ``gm_scale``, correlation time ``tau_s``, plus white parts (``white_scale`` of the
    sigmas, ``floor``); the reference IMU's noise and bias sigmas.
    ``reference_error_model="gauss_markov"`` decorrelates them exactly by differencing
    consecutive keyframes; ``"inflated"`` instead treats them as
    independent per keyframe with sigma inflated by sqrt(tau / keyframe_dt_s), which loses
    the short-term information. Without a reference IMU, the increment information comes
    from the reference attitude and velocity changes (in the differenced factors, or with
    ``"inflated"`` as relative factors of error sigma * sqrt(2 dt / tau)); switching the
    increments off then leaves absolute, inflated reference factors only.

    Adaptation (``adapt_reference_errors``): after the solve, each reference family's white
    level and Gauss-Markov sigma and tau are fitted to its residuals (memscal.graph.
    reference_fit) and the graph is solved again with them, the Gauss-Markov part as
    variables, up to ``adapt_rounds`` times until the model changes by less than 15 %.
    "auto" (default) adapts only when the data contradict the assumed model: a reference
    family's chi2/dim above memscal.quality's warn limit or below its pessimistic limit;
    True always, False never. The report gives the assumed and the used model
    (``report["reference_model"]``).

    Reference attitude (``use_attitude``): None (default) uses it only when the graph has
    no reference IMU increments, where it carries the increment information; True or False
    force it. A reference INS computes its attitude from the same IMU whose increments the
    graph already holds, so its attitude errors are not independent of that IMU's bias, as
    the Gauss-Markov model would take them; on simulated drives, where they are independent,
    adding them still made the z-gyro bias error 2.4 % larger over 48 drives.

    Standstill (``use_standstill``, off by default, see docs/smoother.md): a keyframe is at
    rest when every reference sample within ``standstill_margin_s`` of it has a horizontal
    speed below ``standstill_speed_m_s``, the reference attitude turns by less than
    ``standstill_max_turn_rad`` over that window and, with a reference IMU, that IMU turns
    relative to the Earth by less than ``standstill_max_rotation_rad`` (a turn of the
    standing car that the anchor below would otherwise force into the gyro biases: 0.6 mrad
    about the vertical within a minute moved the MEMS z-gyro bias by 0.42 deg/h without
    this check). The keyframes of one stretch at rest share one pose (an anchor variable)
    up to a white jitter (``standstill_position_jitter_m``; rotation about the local
    vertical ``standstill_yaw_jitter_rad``, about the horizontal axes
    ``standstill_tilt_jitter_rad``) and have zero ECEF velocity up to
    ``standstill_velocity_sigma_m_s``. A standing car does not turn about the vertical,
    whatever the reference's heading error does, so the z gyros meet the vertical Earth
    rate directly: that determines the reference IMU's own z bias, which the MEMS z bias
    otherwise inherits from its prior. Tilt is left nearly free: a car on its suspension
    leans (a passenger shifting: 1e-4 rad), and a tight tilt anchor turned such a lean into
    a horizontal gyro-bias error.
    """

    keyframe_dt_s: float = 1.0
    chunk_keyframes: int = 100
    relinearize_chunks: bool = True     # preintegrate each chunk with the estimate so far
    # sub-blocks per interval fed to gtsam as pseudo-samples (memscal.graph.factors.
    # pseudo_samples): gtsam's velocity-per-gyro-bias Jacobian is off by 1 / (2 n) of itself.
    # A reference attitude (or its IMU) pins the rotation that this error mimics; against
    # GNSS alone nothing does, and memscal.gnss_reference.gnss_config raises it to
    # GNSS_IMU_SUBSTEPS (10 put the mounting 4-6 sigma off there; each sub-block costs
    # 15 us per interval in gtsam's integration)
    imu_substeps: int = 10
    outer_iterations: int = 3
    convergence_sigma: float = 0.3
    final_solver: str = "qr"            # "qr" (Gauss-Newton, chunked QR) or "lm" (Levenberg-
    #                                     Marquardt, whole graph: for verification)
    use_attitude: bool | None = None    # None: only without reference IMU increments
    use_velocity: bool = True
    use_position: bool = True
    use_increments: bool = True
    use_standstill: bool = False
    # IMU stamps regularized against the sample counter (memscal.io.timing)
    regularize_stamps: bool = True
    # white-noise densities the prior lacks identified from a static span of the log
    # (memscal.noise.auto)
    identify_noise: bool = True
    # the MEMS-to-reference time offset (on top of the log's declared one) is estimated,
    # with this prior sigma (s): 10 ms covers host-stamped logs
    estimate_time_offset: bool = True
    time_offset_sigma_s: float = REF.MEMS_TIME_OFFSET_SIGMA_S
    reference_error_model: str = "gauss_markov"
    # the reference's error model (memscal.graph.reference_fit sets its families' scales and
    # taus from the residuals when ``adapt_reference_errors``; a tau <= 1 ms makes a family's
    # factors absolute)
    reference: REF.ReferenceErrorModel = field(default_factory=REF.ReferenceErrorModel)
    adapt_reference_errors: bool | str = "auto"
    adapt_rounds: int = 4
    # the MEMS drift's Gauss-Markov sigma and tau chosen by maximum likelihood where the
    # prior's drift model came from the defaults (memscal.graph.drift_fit): the default
    # drift is a guess that sets how pessimistic or optimistic every sigma is
    adapt_drift: bool = True
    # the MEMS white noise densities (gyro, accelerometer) fitted the same way where neither
    # the factory document nor a standstill of the log gave them (memscal.noise.auto found
    # no static span): the configuration's defaults are guesses
    adapt_noise: bool = True
    # standstill detection (reference speed and turn) and the standstill model
    standstill_speed_m_s: float = 0.05
    standstill_margin_s: float = 2.0
    standstill_max_turn_rad: float = 1e-3
    standstill_max_rotation_rad: float = 2e-5
    standstill_yaw_jitter_rad: float = 2e-5
    standstill_tilt_jitter_rad: float = 1e-3
    standstill_position_jitter_m: float = 2e-3
    standstill_velocity_sigma_m_s: float = 2e-3
    # used when the factory coefficients give no sigma / drift / noise model: a unit
    # nobody describes (memscal.imu_models.UNKNOWN: consumer MEMS, 1 deg/s, 30 mg, 2 %)
    default_gyro_bias_sigma_rad_s: float = UNKNOWN.gyro.bias_sigma
    default_accel_bias_sigma_m_s2: float = UNKNOWN.accel.bias_sigma
    default_matrix_sigma: float = UNKNOWN.gyro.scale_sigma
    default_gyro_gm_sigma_rad_s: float = UNKNOWN.gyro.gm_sigma
    default_accel_gm_sigma_m_s2: float = UNKNOWN.accel.gm_sigma
    default_gm_tau_s: float = 300.0
    default_gyro_noise_rad_sqrt_s: float = 1e-4
    default_accel_noise_m_s_sqrt_s: float = 1e-3
    # the parameter groups estimated (memscal.graph.groups.GROUPS); None: DEFAULT_GROUPS. The others
    # are held at the prior (reported as held)
    estimate_groups: tuple[str, ...] | None = None
    # hold the matrix element of every bias/matrix pair correlated beyond
    # memscal.graph.groups.CORRELATION_LIMIT (a car drive: accel bias against the gravity
    # column) and solve again
    auto_hold: bool = False
    # the vehicle (memscal.vehicle): "car" adds non-holonomic constraints of white sigma
    # nhc_sigma_m_s (lateral and vertical velocity of the no-slip point, which sits at
    # nhc_point_m relative to the reference point or GNSS antenna, vehicle axes FRD, m; None:
    # at it) and, against GNSS alone, the stops and the mounting estimated
    vehicle: str | None = None
    nhc_sigma_m_s: float = 0.1
    nhc_point_m: tuple[float, float, float] | None = None
    extra: dict = field(default_factory=dict)

    def attitude_used(self, reference_imu_in_graph: bool) -> bool:
        """Whether the reference attitude factors enter a graph (see ``use_attitude``)."""
        if self.use_attitude is None:
            return not reference_imu_in_graph
        return bool(self.use_attitude)
