"""Factory bench calibration of one unit: gyro from static and turntable segments,
accelerometer from multi-position static segments, by least squares, by the sequential
generalized Kalman filter (paper eq. 3-4), or as the Ferraris procedure (6 static positions
+ 3 turns), all on the observation model of memscal.bench.model.

Public names: calibrate_bench, BenchResult, add_repeatability, gravity_transitions,
with_table_angles, METHODS.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from memscal.bench import estimate, model
from memscal.bench.segments import Segment, check_segments
from memscal.bench.session import BenchSession
from memscal.coefficients import CoefficientSet, SensorCoefficients
from memscal.errors import MemscalError
from memscal.nav import transform
from memscal.nav.error_model import correct

METHODS = ("ls", "filter", "ferraris")


@dataclass
class BenchResult:
    """Bench coefficients (docs/coefficients.md, source kind "bench") and diagnostics.

    segments: per segment: name, kind, duration_s, gyro/accel residual (z - u - H x, rad/s
    and m/s^2) and normalized residual; static: raw and corrected accel norm (m/s^2) with the
    local gravity; rotation: table angle, raw and corrected turned angle (rad, deg).
    summary: chi-square per degree of freedom, worst norm and angle errors, counts."""

    coefficients: CoefficientSet
    method: str
    gyro: estimate.Estimate
    accel: estimate.Estimate
    segments: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


def _check_ferraris(segments: list[Segment]) -> None:
    ups = {tuple(np.round(s.up_sensor).astype(int)) for s in segments
           if s.kind == "static" and s.up_sensor is not None}
    faces = {tuple(int(v) for v in sign * np.eye(3)[i]) for i in range(3) for sign in (1, -1)}
    missing = faces - ups
    turns = [s for s in segments if s.kind == "rotation" and s.angle_rad is not None]
    axes = np.array([s.axis for s in turns]) if turns else np.zeros((0, 3))
    if missing or np.linalg.matrix_rank(axes, tol=0.5) < 3:
        raise MemscalError(
            "ferraris: the procedure needs 6 static positions (each sensor axis up and down) "
            "and turns of known angle about 3 independent axes; "
            f"missing positions: {sorted(missing) or 'none'}, turn axes: {len(turns)} "
            f"(rank {np.linalg.matrix_rank(axes, tol=0.5) if turns else 0})")


def with_table_angles(session: BenchSession, segments: list[Segment]) -> list[Segment]:
    """Rotation segments without an angle get the angle the table's readout turned over
    them (``session.table_angle_rad``, right-handed about the segment's axis): a measured
    angle beats a commanded rate. Segments the readout does not cover are left as given."""
    if session.table_angle_rad is None or session.table_time_s is None:
        return segments
    tt, ta = session.table_time_s, session.table_angle_rad
    out = []
    for s in segments:
        if s.kind == "rotation" and s.angle_rad is None:
            t0 = session.time_s[s.start - 1] if s.start > 0 else session.time_s[0] - session.dt_s
            t1 = session.time_s[s.stop - 1]
            if tt[0] <= t0 and t1 <= tt[-1]:
                a0, a1 = np.interp([t0, t1], tt, ta)
                s = dataclasses.replace(s, angle_rad=float(a1 - a0))
        out.append(s)
    return out


def _floor(drift: CoefficientSet | None, which: str) -> np.ndarray:
    if drift is None:
        return np.zeros(3)
    gm = getattr(drift, which).gauss_markov
    return np.zeros(3) if gm is None else np.asarray(gm.sigma, dtype=float)


def _residuals(obs: list[model.Observation], est: estimate.Estimate, with_table: bool):
    out = {}
    chi2 = 0.0
    for o in obs:
        res = o.z - o.u - o.h @ est.x
        r = estimate.observation_covariance(o, with_table, est.matrix)
        chi2 += float(res @ np.linalg.solve(r, res))
        out[o.segment.name] = (res, res / np.sqrt(np.diag(r)))
    dof = max(3 * len(obs) - 12, 1)
    return out, chi2 / dof


def calibrate_bench(session: BenchSession, segments: list[Segment], method: str = "filter",
                    table_errors: model.TableErrors | None = None,
                    drift: CoefficientSet | None = None) -> BenchResult:
    """Estimate gyro and accelerometer bias and K (scale factors + misalignments) with
    1-sigma from a bench session.

    method: "ls" (weighted least squares, sensor noise only), "filter" (sequential
        generalized Kalman filter with the table's errors), "ferraris" (checks that the
        segments are a Ferraris session, then least squares: with 6 positions and 3 turns
        this is the Ferraris et al. solution).
    table_errors: the bench's 1-sigma errors (TableErrors); used by "filter" only.
    drift: a coefficients document whose Gauss-Markov sigmas (e.g. from ``memscal noise``)
        bound the in-run drift: added to every segment's error and, since a drift correlated
        over the session does not average out between segments, to the bias variance.
    """
    if method not in METHODS:
        raise MemscalError(f"unknown bench method {method!r}; known: {', '.join(METHODS)}")
    if not segments:
        raise MemscalError("bench: no segments (give a segment list or detect them)")
    check_segments(segments, len(session))
    segments = with_table_angles(session, segments)
    if method == "ferraris":
        _check_ferraris(segments)
    table = table_errors or model.TableErrors()
    g_density = model.sensor_noise_density(session.dtheta_rad, segments, session.dt_s)
    a_density = model.sensor_noise_density(session.dvel_m_s, segments, session.dt_s)
    if g_density is None or a_density is None:
        raise MemscalError("bench: no static segment of at least 10 samples: the sensor noise "
                           "(the weights) cannot be measured")
    g_obs = model.gyro_observations(session, segments, g_density, _floor(drift, "gyro"),
                                    table)
    a_obs = model.accel_observations(session, segments, a_density, _floor(drift, "accel"),
                                     table)
    solve = estimate.sequential_filter if method == "filter" else estimate.least_squares
    g_est = solve(g_obs, "gyro")
    a_est = solve(a_obs, "accel")
    with_table = method == "filter"
    g_res, g_chi2 = _residuals(g_obs, g_est, with_table)
    a_res, a_chi2 = _residuals(a_obs, a_est, with_table)
    # residuals larger than the error model explains: scale the sigmas (Birge ratio)
    g_scale, a_scale = np.sqrt(max(g_chi2, 1.0)), np.sqrt(max(a_chi2, 1.0))
    g_est.p *= g_scale**2
    a_est.p *= a_scale**2
    # a drift correlated over the session (tau ~ its length) does not average out between
    # segments: it is a bias error of up to its sigma
    for est, which in ((g_est, "gyro"), (a_est, "accel")):
        est.p[:3, :3] += np.diag(_floor(drift, which) ** 2)

    seg_report = []
    gravity = session.gravity_m_s2
    norm_err, angle_err = [], []
    for s in segments:
        dur = s.n / session.rate_hz
        entry: dict[str, Any] = {"name": s.name, "kind": s.kind, "start": s.start,
                                 "stop": s.stop, "duration_s": dur}
        if s.name in g_res:
            entry["gyro_residual_rad_s"], entry["gyro_residual_normalized"] = g_res[s.name]
        if s.name in a_res:
            entry["accel_residual_m_s2"], entry["accel_residual_normalized"] = a_res[s.name]
        if s.kind == "static":
            f = session.dvel_m_s[s.start:s.stop].sum(axis=0) / dur
            corrected = float(np.linalg.norm(correct(f, a_est.bias, a_est.matrix, 1.0)))
            entry.update(raw_accel_norm_m_s2=float(np.linalg.norm(f)),
                         corrected_accel_norm_m_s2=corrected, gravity_m_s2=gravity)
            norm_err.append(corrected - gravity)
        else:
            turned = session.dtheta_rad[s.start:s.stop].sum(axis=0)
            table_angle = s.angle_rad if s.angle_rad is not None else s.rate_rad_s * dur
            raw = float(s.axis @ turned)
            corr = float(s.axis @ correct(turned, g_est.bias, g_est.matrix, dur))
            entry.update(table_angle_rad=table_angle, raw_angle_rad=raw,
                         corrected_angle_rad=corr, table_angle_deg=np.rad2deg(table_angle),
                         raw_angle_deg=np.rad2deg(raw), corrected_angle_deg=np.rad2deg(corr))
            angle_err.append(corr - table_angle)
        seg_report.append(entry)
    transitions = gravity_transitions(session, segments, g_est, a_est)
    summary = {
        "method": method, "static_segments": sum(s.kind == "static" for s in segments),
        "rotation_segments": sum(s.kind == "rotation" for s in segments),
        "accel_positions_used": len(a_obs),
        "gyro_chi2_per_dof": g_chi2, "accel_chi2_per_dof": a_chi2,
        "max_abs_norm_error_m_s2": float(np.max(np.abs(norm_err))) if norm_err else None,
        "max_abs_angle_error_deg": float(np.rad2deg(np.max(np.abs(angle_err))))
        if angle_err else None,
        "gyro_sigma_scale": g_scale, "accel_sigma_scale": a_scale,
        "table_errors": table.to_json() if with_table else None,
        "transitions": transitions,
        "max_abs_transition_error_deg": max(
            (abs(t["corrected_error_deg"]) for t in transitions), default=None),
        "lat_rad": session.lat_rad, "height_m": session.height_m, "gravity_m_s2": gravity,
    }

    def sensor(est: estimate.Estimate, density, which: str) -> SensorCoefficients:
        gm = None if drift is None else copy.deepcopy(getattr(drift, which).gauss_markov)
        return SensorCoefficients(bias=est.bias, matrix=est.matrix, bias_sigma=est.bias_sigma,
                                  matrix_sigma=est.matrix_sigma, gauss_markov=gm,
                                  noise_density=density)

    coeffs = CoefficientSet(
        gyro=sensor(g_est, g_density, "gyro"), accel=sensor(a_est, a_density, "accel"),
        unit_serial=session.unit_serial, imu_model=session.imu_model, source_kind="bench",
        source_detail=(f"memscal bench, method {method}, {summary['static_segments']} static "
                       f"+ {summary['rotation_segments']} rotation segments"
                       + (f", {session.source}" if session.source else "")),
        report={"bench": summary, "segments": seg_report})
    return BenchResult(coeffs, method, g_est, a_est, seg_report, summary)


def _turn(dtheta: np.ndarray) -> np.ndarray:
    """DCM sensor(end) -> sensor(start) of a chain of angle increments (each applied as
    one rotation vector, sensor axes)."""
    q = transform.quat_from_rotvec(dtheta)
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for qw, qx, qy, qz in q.tolist():   # Hamilton product, scalar first
        w, x, y, z = (w * qw - x * qx - y * qy - z * qz, w * qx + x * qw + y * qz - z * qy,
                      w * qy - x * qz + y * qw + z * qx, w * qz + x * qy - y * qx + z * qw)
    return transform.quat_to_dcm(np.array([w, x, y, z]))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0))))


def gravity_transitions(session: BenchSession, segments: list[Segment],
                        gyro: estimate.Estimate | None, accel: estimate.Estimate | None,
                        max_gap_s: float = 60.0) -> list[dict[str, Any]]:
    """An independent check of the gyro calibration: between two consecutive static
    segments at most ``max_gap_s`` apart, the (corrected) gyro increments turn the first
    position's specific-force direction into the second's. Returns per pair the angle between
    predicted and measured direction, deg, raw (uncorrected data) and corrected. The Earth
    rate over the gap (<= 0.25 deg per minute) is not modelled."""
    statics = sorted((s for s in segments if s.kind == "static"), key=lambda s: s.start)
    out = []
    for a, b in itertools.pairwise(statics):
        gap = (b.start - a.stop) / session.rate_hz
        if gap <= 0 or gap > max_gap_s:
            continue
        f_a = session.dvel_m_s[a.start:a.stop].mean(axis=0)
        f_b = session.dvel_m_s[b.start:b.stop].mean(axis=0)
        inc = session.dtheta_rad[a.stop:b.start]
        entry = {"from": a.name, "to": b.name, "gap_s": gap,
                 "raw_error_deg": _angle_deg(_turn(inc).T @ f_a, f_b)}
        if gyro is not None and accel is not None:
            dt = session.dt_s
            fa_c = correct(f_a, accel.bias, accel.matrix, dt)
            fb_c = correct(f_b, accel.bias, accel.matrix, dt)
            inc_c = correct(inc, gyro.bias, gyro.matrix, dt)
            entry["corrected_error_deg"] = _angle_deg(_turn(inc_c).T @ fa_c, fb_c)
        out.append(entry)
    return out


def add_repeatability(coeffs: CoefficientSet, profile) -> CoefficientSet:
    """A copy of bench coefficients whose sigmas also hold the unit's turn-on to turn-on and
    bench-to-vehicle changes, given as a sensor profile (memscal.sim.profiles.UnitProfile or
    its name, e.g. "gkv10-bench": the residual after a factory bench): sigma^2 + profile^2
    per element. Drift and noise models missing from ``coeffs`` are taken from the profile.
    This is what a factory file used as the dynamic calibration's prior should say."""
    from memscal.sim import profiles

    if isinstance(profile, str):
        if profile not in profiles.PROFILES:
            raise MemscalError(f"unknown profile {profile!r}; known: "
                               f"{', '.join(profiles.PROFILES)}")
        profile = profiles.PROFILES[profile]
    prior = profiles.factory_prior(profile, coeffs.unit_serial)
    out = copy.deepcopy(coeffs)
    for which in ("gyro", "accel"):
        s, p = getattr(out, which), getattr(prior, which)
        zero3, zero33 = np.zeros(3), np.zeros((3, 3))
        s.bias_sigma = np.hypot(zero3 if s.bias_sigma is None else s.bias_sigma, p.bias_sigma)
        s.matrix_sigma = np.hypot(zero33 if s.matrix_sigma is None else s.matrix_sigma,
                                  p.matrix_sigma)
        if s.gauss_markov is None:
            s.gauss_markov = p.gauss_markov
        if s.noise_density is None:
            s.noise_density = p.noise_density
    out.source_detail += f"; sigmas include the repeatability of profile {profile.name}"
    return out
