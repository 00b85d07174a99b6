"""The independent simulation mode: a log as another lab's equipment would record it, made
so that it can differ from every assumption of the estimators.

- **Clocks.** Each stream samples on its own oscillator (``StreamTiming``): its own rate
  error (ppm), a sub-sample phase against the others, white stamp jitter, and a constant
  stamp delay that the log may or may not declare (``mems_time_offset_s``). The true
  increments of each stream are integrated over that stream's own true sample intervals
  (nothing is resampled or shared between grids).
- **Set-up.** The MEMS case is mounted at any rotation (180 deg flips plus a few degrees) at
  a lever arm from the reference; the log may declare both exactly, or not.
- **Reference errors** are sums of components (``ErrorComponent``: Gauss-Markov of any
  sigma and tau, white, sinusoidal such as a Schuler oscillation), and the log reports
  sigmas that may be 0.3x..3x the true ones or none at all. Reference outages remove its
  output (and, optionally, its IMU) for given spans; MEMS dropouts remove MEMS samples.
- **MEMS errors** are applied here, not through memscal.nav.error_model (which the
  estimators invert): the Gauss-Markov drift is an Ornstein-Uhlenbeck process simulated
  on its own 0.1 s grid and averaged over each sample, white noise is drawn per sample of
  the stream's true length, and the truth is what the declared axes see,
  ``(I + K) R - I`` with ``R`` the undeclared part of the mounting.

Shared with the estimators, and why it is trusted: the analytic kinematics and their
quadrature (``sim.trajectory``, ``sim.imu``: checked against closed-form inertial
trajectories, tests/test_strapdown_closed_form.py, and against differentiated positions,
tests/test_sim.py), WGS-84 (``nav.earth``: checked against published gravity and radii,
tests/test_nav_earth_transform.py) and rotations (``nav.transform``: round trips and closed
forms, same file). Those are physics both sides must share; the strapdown and preintegration
code that integrates the simulated increments is the estimators' and is checked against this
simulator, not used by it.

Public names: StreamTiming, ErrorComponent, ReferenceErrors, IndependentConfig,
simulate_independent.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from numba import njit

from memscal import __version__
from memscal.coefficients import CoefficientSet, Mounting, SensorCoefficients
from memscal.io.records import CalibrationLog, GnssFixes, ImuSamples, LogMetadata, ReferenceNav
from memscal.nav import transform
from memscal.sim import imu, profiles, trajectory
from memscal.sim.drive import SimulationResult


@dataclass(frozen=True)
class StreamTiming:
    """How one stream samples and stamps, against true time (s).

    Sample k covers the true interval (phase + k T, phase + (k+1) T] with
    ``T = 1 / (rate_hz (1 + rate_error_ppm 1e-6))``; its stamp is the interval end plus
    ``stamp_delay_s`` plus white jitter of ``jitter_s`` (1-sigma)."""

    rate_hz: float
    phase_s: float = 0.0
    rate_error_ppm: float = 0.0
    jitter_s: float = 0.0
    stamp_delay_s: float = 0.0

    def sample_starts(self, end_s: float) -> np.ndarray:
        period = 1.0 / (self.rate_hz * (1.0 + 1e-6 * self.rate_error_ppm))
        return self.phase_s + np.arange(int((end_s - self.phase_s) / period) + 1) * period


@dataclass(frozen=True)
class ErrorComponent:
    """One part of a reference output error, per axis (N, E, D; attitude about N, E, D).

    kind "gauss_markov": stationary first-order Gauss-Markov of ``sigma`` and correlation
    time ``tau_s``; "white": independent per sample; "sine": ``sigma sqrt(2) sin(2 pi t /
    tau_s + random phase)`` (tau_s the period, e.g. 5064 s for the Schuler oscillation)."""

    kind: str
    sigma: tuple[float, float, float]
    tau_s: float = 0.0

    def __post_init__(self):
        if self.kind not in ("gauss_markov", "white", "sine"):
            raise ValueError(f"unknown error component kind {self.kind!r}")
        if self.kind != "white" and not self.tau_s > 0:
            raise ValueError(f"{self.kind} error component needs tau_s > 0")

    def sample(self, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        sig = np.asarray(self.sigma, float)
        if self.kind == "white":
            return sig * rng.standard_normal((t.size, 3))
        if self.kind == "sine":
            ph = rng.uniform(0.0, 2.0 * np.pi, 3)
            return sig * np.sqrt(2.0) * np.sin(2.0 * np.pi * t[:, None] / self.tau_s + ph)
        return _ornstein_uhlenbeck(t, sig, self.tau_s, rng)


def _ornstein_uhlenbeck(t: np.ndarray, sigma: np.ndarray, tau_s: float,
                        rng: np.random.Generator) -> np.ndarray:
    """Stationary OU process (n, 3) at increasing times t (any spacing), exact transitions."""
    x0 = sigma * rng.standard_normal(3)
    phi = np.exp(-np.diff(t) / tau_s)
    w = rng.standard_normal((t.size - 1, 3)) * (sigma * np.sqrt(1.0 - phi**2)[:, None])
    return _recursion(x0, phi, w)


@njit(cache=True)
def _recursion(x0, phi, w):  # pragma: no cover - compiled
    x = np.empty((phi.size + 1, 3))
    x[0] = x0
    for k in range(1, phi.size + 1):
        for j in range(3):
            x[k, j] = phi[k - 1] * x[k - 1, j] + w[k - 1, j]
    return x


def _total_sigma(parts: tuple[ErrorComponent, ...]) -> np.ndarray:
    return np.sqrt(sum(np.asarray(p.sigma, float) ** 2 for p in parts)) if parts \
        else np.zeros(3)


def _default_parts(sigma, tau):
    return (ErrorComponent("gauss_markov", tuple(sigma), tau),)


@dataclass(frozen=True)
class ReferenceErrors:
    """True reference output errors and what its log reports: sigmas = the true stationary
    sigma (root sum of squares of the components) times ``reported_scale`` per family, or
    no sigmas at all (``report_sigmas`` False)."""

    position: tuple[ErrorComponent, ...] = _default_parts(
        profiles.REFERENCE.pos_sigma_m, profiles.REFERENCE.pos_tau_s)
    velocity: tuple[ErrorComponent, ...] = _default_parts(
        profiles.REFERENCE.vel_sigma_m_s, profiles.REFERENCE.vel_tau_s)
    attitude: tuple[ErrorComponent, ...] = _default_parts(
        profiles.REFERENCE.att_sigma_rad, profiles.REFERENCE.att_tau_s)
    reported_scale: float = 1.0
    report_sigmas: bool = True

    @classmethod
    def gauss_markov(cls, pos_tau_s=None, vel_tau_s=None, att_tau_s=None, sigma_scale=1.0,
                     reported_scale=1.0) -> ReferenceErrors:
        """The default processes with other correlation times and sigmas."""
        r = profiles.REFERENCE
        s = float(sigma_scale)
        return cls(_default_parts(np.multiply(r.pos_sigma_m, s), pos_tau_s or r.pos_tau_s),
                   _default_parts(np.multiply(r.vel_sigma_m_s, s), vel_tau_s or r.vel_tau_s),
                   _default_parts(np.multiply(r.att_sigma_rad, s), att_tau_s or r.att_tau_s),
                   reported_scale)

    @classmethod
    def white(cls, pos_m=0.05, vel_m_s=0.01, att_rad=8.7266e-5,
              reported_scale=1.0) -> ReferenceErrors:
        """White errors only (a post-processed truth, i2Nav-like; 8.7266e-5 rad = 0.005 deg)."""
        return cls((ErrorComponent("white", (pos_m,) * 3),),
                   (ErrorComponent("white", (vel_m_s,) * 3),),
                   (ErrorComponent("white", (att_rad,) * 3),), reported_scale)


@dataclass
class IndependentConfig:
    """The independent simulation; rates are nominal (what the log declares)."""

    profile: str = "gkv10-bench"
    seed: int = 1
    driving_s: float = 3600.0
    stationary_s: float = 740.0
    #: "car": a car drive (sim.trajectory.make_drive); "agile": handheld or drone-like motion
    #: exciting every axis, with stops (sim.trajectory.make_agile)
    trajectory: str = "car"
    lat0_deg: float = 59.94
    lon0_deg: float = 30.31
    height0_m: float = 50.0
    mems: StreamTiming = field(default_factory=lambda: StreamTiming(200.0))
    mems_counter: bool = True
    #: True: the log declares the true offset (-mems.stamp_delay_s); False: none; a number:
    #: the log declares that (a capture alignment's residual error is the difference)
    declare_mems_offset: bool | float = True
    reference_rate_hz: float = 100.0
    reference_phase_s: float = 0.0
    reference_imu: StreamTiming | None = field(default_factory=lambda: StreamTiming(100.0))
    gnss_rate_hz: float = 5.0
    #: the receiver's white errors (N, E, D m; m/s) instead of the reference profile's
    #: (single point, 1-2 m): an RTK fix is ~0.02 m
    gnss_pos_sigma_m: tuple[float, float, float] | None = None
    gnss_vel_sigma_m_s: float | None = None
    mounting_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    declared_mounting_rpy_deg: tuple[float, float, float] | None = None
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    declared_lever_arm_m: tuple[float, float, float] | None = None
    reference_errors: ReferenceErrors = field(default_factory=ReferenceErrors)
    reference_outages: tuple[tuple[float, float], ...] = ()      # (start_s, length_s)
    reference_imu_outages: tuple[tuple[float, float], ...] = ()
    mems_dropouts: tuple[tuple[float, float], ...] = ()
    unit_serial: str = "SIM-IND-0001"
    #: the unit's white noise instead of the profile's (rad/sqrt(s), m/s/sqrt(s))
    gyro_noise_density: float | None = None
    accel_noise_density: float | None = None
    #: the log's factory coefficients carry the unit's noise and drift model (False: a log
    #: that says nothing about its noise)
    factory_noise: bool = True
    #: the log carries the profile's factory coefficients (False: raw data of a unit nobody
    #: describes; the calibration then starts from the broad prior of memscal.imu_models)
    factory_coefficients: bool = True

    def describe(self) -> dict:
        d = asdict(self)
        d["mode"] = "independent"
        return d


def _outside(t: np.ndarray, spans) -> np.ndarray:
    keep = np.ones(t.size, bool)
    for start, length in spans:
        keep &= ~((t > start) & (t <= start + length))
    return keep


def _grid_from_zero(instants: np.ndarray) -> tuple[np.ndarray, int]:
    """The integration grid [0, instants...] (every stream's trajectory starts at the same
    point at t = 0) and how many leading grid intervals are not samples."""
    if instants[0] <= 0.0:
        return instants, 0
    return np.concatenate([[0.0], instants]), 1


def _stream_truth(kin, starts: np.ndarray, cfg: IndependentConfig, lever_b):
    """True increments (reference body axes, at ``lever_b`` from the reference point) over
    the intervals between consecutive ``starts``; and the trajectory at their ends."""
    grid, skip = _grid_from_zero(starts)
    traj, nodes = imu.true_trajectory(kin, grid, np.deg2rad(cfg.lat0_deg),
                                      np.deg2rad(cfg.lon0_deg), cfg.height0_m)
    inc = imu.true_increments(kin, traj, nodes, lever_b)
    return inc.dtheta_rad[skip:], inc.dvel_m_s[skip:]


def _measured(true_inc: np.ndarray, dt: np.ndarray, bias, matrix, drift_mean, density,
              rng: np.random.Generator) -> np.ndarray:
    """(I + K) true + b dt + mean drift dt + white noise of the sample's own length."""
    out = true_inc @ (np.eye(3) + np.asarray(matrix)).T + np.asarray(bias)[None, :] * dt[:, None]
    if drift_mean is not None:
        out += drift_mean * dt[:, None]
    if density is not None:
        out += rng.standard_normal(true_inc.shape) * np.asarray(density)[None, :] \
            * np.sqrt(dt)[:, None]
    return out


def _drift_over_samples(sc: SensorCoefficients, starts: np.ndarray, end_s: float,
                        rng: np.random.Generator):
    """Mean of an OU drift (own 0.1 s grid, linear in between) over each sample interval."""
    gm = sc.gauss_markov
    if gm is None or not np.any(np.asarray(gm.sigma) > 0):
        return None
    tau = 1.0 / np.asarray(gm.A, float)
    grid = np.arange(0.0, end_s + 0.2, 0.1)
    x = np.stack([_ornstein_uhlenbeck(grid, np.full(3, gm.sigma[j]), tau[j], rng)[:, j]
                  for j in range(3)], axis=-1)
    mid = 0.5 * (starts[:-1] + starts[1:])          # linear: the mean is the midpoint value
    return np.stack([np.interp(mid, grid, x[:, j]) for j in range(3)], axis=-1)


def _effective_truth(truth: CoefficientSet, r: np.ndarray) -> CoefficientSet:
    """Coefficients as seen in the declared axes: w_meas = (I + K) R w_declared + b."""

    def one(sc: SensorCoefficients) -> SensorCoefficients:
        k = (np.eye(3) + sc.matrix) @ r - np.eye(3)
        return SensorCoefficients(bias=sc.bias.copy(), matrix=k, gauss_markov=sc.gauss_markov,
                                  noise_density=sc.noise_density)

    return CoefficientSet(gyro=one(truth.gyro), accel=one(truth.accel),
                          unit_serial=truth.unit_serial, imu_model=truth.imu_model,
                          source_kind="truth", source_detail=truth.source_detail
                          + " (in the declared MEMS axes)")


def _stamps(instants, timing: StreamTiming, rng) -> np.ndarray:
    t = instants + timing.stamp_delay_s
    if timing.jitter_s > 0:
        t = t + timing.jitter_s * rng.standard_normal(instants.size)
        # a logger never reorders samples: keep the stamps increasing
        t = np.maximum.accumulate(t)
        bump = np.flatnonzero(np.diff(t) <= 0) + 1
        t[bump] += 1e-7
    return t


def simulate_independent(cfg: IndependentConfig,
                         progress: Callable[[str, float], None] | None = None
                         ) -> SimulationResult:
    """Run the independent simulation (see the module docstring)."""
    if cfg.profile not in profiles.PROFILES:
        raise ValueError(f"unknown profile {cfg.profile!r}; known: "
                         f"{', '.join(profiles.PROFILES)}")
    prof = profiles.PROFILES[cfg.profile]
    ss = np.random.SeedSequence([cfg.seed, 0x1D])
    rng_drive, rng_unit, rng_mems, rng_ref, rng_gnss, rng_clock = (
        np.random.default_rng(s) for s in ss.spawn(6))
    report = progress or (lambda phase, frac: None)
    timings: dict[str, float] = {}
    t_start = _time.perf_counter()
    makers = {"car": trajectory.make_drive, "agile": trajectory.make_agile}
    if cfg.trajectory not in makers:
        raise ValueError(f"unknown trajectory {cfg.trajectory!r}; known: car, agile")
    drive = makers[cfg.trajectory](rng_drive, cfg.driving_s, cfg.stationary_s)
    kin, end = drive.kinematics, drive.duration_s
    c_true = transform.euler_to_dcm(*np.deg2rad(cfg.mounting_rpy_deg))   # MEMS -> ref body
    mount_dec = cfg.mounting_rpy_deg if cfg.declared_mounting_rpy_deg is None \
        else cfg.declared_mounting_rpy_deg
    c_dec = transform.euler_to_dcm(*np.deg2rad(mount_dec))
    lever = np.asarray(cfg.lever_arm_m, float)
    lever_dec = lever if cfg.declared_lever_arm_m is None \
        else np.asarray(cfg.declared_lever_arm_m, float)

    # ---- MEMS: own oscillator, at the lever arm, in its own axes
    report("mems", 0.0)
    starts = cfg.mems.sample_starts(end)
    dth_b, dv_b = _stream_truth(kin, starts, cfg, lever if np.any(lever) else None)
    dth_true, dv_true = dth_b @ c_true, dv_b @ c_true          # rows: C_true^T x
    prof = _with_noise(prof, cfg.gyro_noise_density, cfg.accel_noise_density)
    truth = profiles.draw_truth(prof, rng_unit, cfg.unit_serial)
    dt = np.diff(starts)
    gdrift = _drift_over_samples(truth.gyro, starts, end, rng_mems)
    adrift = _drift_over_samples(truth.accel, starts, end, rng_mems)
    dth = _measured(dth_true, dt, truth.gyro.bias, truth.gyro.matrix, gdrift,
                    truth.gyro.noise_density, rng_mems)
    dv = _measured(dv_true, dt, truth.accel.bias, truth.accel.matrix, adrift,
                   truth.accel.noise_density, rng_mems)
    instants = starts[1:]
    keep = _outside(instants, cfg.mems_dropouts)
    counter = (np.arange(1, instants.size + 1) % (1 << 32)).astype(np.uint32)
    mems = ImuSamples(_stamps(instants, cfg.mems, rng_clock)[keep], dth[keep], dv[keep],
                      (35.0 - 15.0 * np.exp(-instants / 900.0))[keep],
                      counter[keep] if cfg.mems_counter else None)
    timings["mems"] = _time.perf_counter() - t_start

    # ---- reference IMU: its own timing, at the reference point, reference body axes
    report("reference imu", 0.4)
    t0 = _time.perf_counter()
    ref_imu = None
    rp = profiles.REFERENCE
    if cfg.reference_imu is not None:
        rs = cfg.reference_imu.sample_starts(end)
        rth, rdv = _stream_truth(kin, rs, cfg, None)
        rdt = np.diff(rs)
        rth = _measured(rth, rdt, rp.imu_gyro_bias_rad_s * rng_ref.standard_normal(3),
                        np.zeros((3, 3)), None, np.full(3, rp.imu_gyro_arw), rng_ref)
        rdv = _measured(rdv, rdt, rp.imu_accel_bias_m_s2 * rng_ref.standard_normal(3),
                        np.zeros((3, 3)), None, np.full(3, rp.imu_accel_vrw), rng_ref)
        ri = rs[1:]
        rk = _outside(ri, cfg.reference_imu_outages)
        ref_imu = ImuSamples(_stamps(ri, cfg.reference_imu, rng_clock)[rk], rth[rk], rdv[rk])
    timings["reference_imu"] = _time.perf_counter() - t0

    # ---- reference output at its own instants (its stamps are the time base)
    report("reference", 0.7)
    t0 = _time.perf_counter()
    period = 1.0 / cfg.reference_rate_hz
    tr = cfg.reference_phase_s + np.arange(1, int((end - cfg.reference_phase_s) / period) + 1) \
        * period
    grid, skip = _grid_from_zero(tr)
    traj, _ = imu.true_trajectory(kin, grid, np.deg2rad(cfg.lat0_deg), np.deg2rad(cfg.lon0_deg),
                                  cfg.height0_m)
    sl = slice(skip, None)
    e = cfg.reference_errors
    pos_err = sum(p.sample(tr, rng_ref) for p in e.position) if e.position else 0.0
    vel_err = sum(p.sample(tr, rng_ref) for p in e.velocity) if e.velocity else 0.0
    att_err = sum(p.sample(tr, rng_ref) for p in e.attitude) if e.attitude else \
        np.zeros((tr.size, 3))
    lat, lon, hgt = transform.ned_offset_to_geodetic(
        traj.lat_rad[sl], traj.lon_rad[sl], traj.height_m[sl],
        pos_err + np.zeros((tr.size, 3)))
    quat = transform.quat_normalize(transform.quat_mult(transform.quat_from_rotvec(att_err),
                                                        traj.quat_bn[sl]))

    def reported(parts):
        if not e.report_sigmas:
            return None
        return np.tile(_total_sigma(parts) * e.reported_scale, (tr.size, 1))

    rk = _outside(tr, cfg.reference_outages)
    ps, vs, ats = reported(e.position), reported(e.velocity), reported(e.attitude)
    reference = ReferenceNav(
        tr[rk], lat[rk], lon[rk], hgt[rk], (traj.vel_ned_m_s[sl] + vel_err)[rk], quat[rk],
        None if ps is None else ps[rk], None if vs is None else vs[rk],
        None if ats is None else ats[rk])
    gt = np.arange(1, int(end * cfg.gnss_rate_hz) + 1) / cfg.gnss_rate_hz
    gtraj, _ = imu.true_trajectory(kin, np.concatenate([[0.0], gt]), np.deg2rad(cfg.lat0_deg),
                                   np.deg2rad(cfg.lon0_deg), cfg.height0_m)
    gsig = np.asarray(rp.gnss_pos_sigma_m if cfg.gnss_pos_sigma_m is None
                      else cfg.gnss_pos_sigma_m)
    gvel = rp.gnss_vel_sigma_m_s if cfg.gnss_vel_sigma_m_s is None else cfg.gnss_vel_sigma_m_s
    glat, glon, ghgt = transform.ned_offset_to_geodetic(
        gtraj.lat_rad[1:], gtraj.lon_rad[1:], gtraj.height_m[1:],
        gsig * rng_gnss.standard_normal((gt.size, 3)))
    gk = _outside(gt, cfg.reference_outages)
    gnss = GnssFixes(gt[gk], glat[gk], glon[gk], ghgt[gk], np.tile(gsig, (int(gk.sum()), 1)),
                     (gtraj.vel_ned_m_s[1:] + gvel
                      * rng_gnss.standard_normal((gt.size, 3)))[gk],
                     np.full((int(gk.sum()), 3), gvel))
    timings["reference"] = _time.perf_counter() - t0

    factory = None
    if cfg.profile != "gkv10" and cfg.factory_coefficients:
        fp = profiles.factory_prior(prof, cfg.unit_serial)
        if not cfg.factory_noise:
            for sc in (fp.gyro, fp.accel):
                sc.noise_density, sc.gauss_markov = None, None
        factory = fp.to_json()
    delay = cfg.mems.stamp_delay_s
    meta = LogMetadata(
        unit_serial=cfg.unit_serial, imu_model=prof.imu_model, mems_rate_hz=cfg.mems.rate_hz,
        reference_rate_hz=cfg.reference_rate_hz,
        reference_imu_rate_hz=None if cfg.reference_imu is None else cfg.reference_imu.rate_hz,
        gnss_rate_hz=cfg.gnss_rate_hz, lever_arm_m=lever_dec,
        mounting_rpy_rad=np.deg2rad(mount_dec), factory_coefficients=factory,
        stationary_end_s=drive.stationary_end_s, time_base="sim",
        source=f"memscal {__version__} independent simulator, profile {cfg.profile}, "
               f"seed {cfg.seed}",
        extra={"stops_s": [list(s) for s in drive.stops],
               "start_deg": [cfg.lat0_deg, cfg.lon0_deg], "start_height_m": cfg.height0_m,
               "simulation": _json_safe(cfg.describe())},
        mems_time_offset_s=_declared_offset(cfg.declare_mems_offset, -delay))
    log = CalibrationLog(meta, mems, reference, ref_imu, gnss)
    r_res = c_true.T @ c_dec
    eff = truth if np.allclose(r_res, np.eye(3), atol=1e-15) else _effective_truth(truth, r_res)
    eff.mounting = Mounting(np.deg2rad(mount_dec))     # the frame of eff's matrices
    traj_ref = imu.TrueTrajectory(tr, traj.lat_rad[sl], traj.lon_rad[sl], traj.height_m[sl],
                                  traj.vel_ned_m_s[sl], traj.quat_bn[sl])
    drifts = {name: d for name, d in (("gyro_gm_rad_s", gdrift), ("accel_gm_m_s2", adrift))
              if d is not None}
    timings["total"] = _time.perf_counter() - t_start
    report("done", 1.0)
    return SimulationResult(log, eff, traj_ref, drive, drifts, timings)


def _with_noise(prof: profiles.UnitProfile, gyro: float | None, accel: float | None):
    from dataclasses import replace

    if gyro is not None:
        prof = replace(prof, gyro=replace(prof.gyro, noise_density=float(gyro)))
    if accel is not None:
        prof = replace(prof, accel=replace(prof.accel, noise_density=float(accel)))
    return prof


def _declared_offset(declare: bool | float, true_offset_s: float) -> float | None:
    if declare is True:
        return true_offset_s if true_offset_s != 0.0 else None
    if declare is False:
        return None
    return float(declare)


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj
