"""From a calibration log to the smoother's inputs: keyframes, the reference at keyframes
expressed for the MEMS sensor in ECEF, per-sample Earth-rotation and Coriolis terms, and
reference IMU increments per interval. Only the body axes of the Earth terms depend on the
estimate: the final passes take them from the smoother's own attitude (AttitudeErrors).

Frames: the smoother's navigation frame is ECEF (WGS-84), in which a drive of tens of
kilometres keeps one frame and gravity is evaluated where the car is. gtsam's preintegration
treats its navigation frame as non-rotating, so the Earth rate (``we_b``) and the Coriolis
acceleration ``2 omega_ie x v`` (``ac_b``, with the reference velocity) are removed from the
MEMS increments before preintegration; normal gravity (which contains the centrifugal term)
at each interval's midpoint is the preintegration's gravity vector.

Public names: ReferenceAtKeyframes, fill_outages, window, reference_at_keyframes,
earth_terms_in_body, reference_imu_for_mems, mems_pose_in_ecef, AttitudeErrors, at_rest,
rotation_in_window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.graph._kernels import earth_terms_body
from memscal.io.records import ImuSamples, LogMetadata, ReferenceNav
from memscal.nav import earth, increments, strapdown, transform
from memscal.nav.epochs import outages
from memscal.nav.interpolate import interpolate_reference


@dataclass
class ReferenceAtKeyframes:
    """Reference state moved to the MEMS sensor, in ECEF, with covariances.

    rot_be: (K, 3, 3) MEMS body to ECEF; pos_e: (K, 3) m; vel_e: (K, 3) m/s;
    att_cov_b: (K, 3, 3) attitude error covariance in MEMS body axes (rad^2);
    pos_cov_b: (K, 3, 3) position covariance in MEMS body axes (m^2), as gtsam's Pose3
    tangent orders them; att_cov_e, pos_cov_e: the same in ECEF axes; vel_cov_e: (K, 3, 3)
    (m/s)^2 in ECEF. All as the reference reports them (not inflated). gravity_e: (K, 3)
    normal gravity, m/s^2, the mean over interval k (from keyframe k to k+1). c_ne: (K, 3, 3)
    NED to ECEF at the reference position.
    """

    rot_be: np.ndarray
    pos_e: np.ndarray
    vel_e: np.ndarray
    att_cov_b: np.ndarray
    pos_cov_b: np.ndarray
    vel_cov_e: np.ndarray
    gravity_e: np.ndarray
    att_cov_e: np.ndarray
    pos_cov_e: np.ndarray
    c_ne: np.ndarray


def fill_outages(ref: ReferenceNav, spacing_s: float, imus: list[tuple[ImuSamples, bool]],
                 meta: LogMetadata) -> ReferenceNav:
    """The reference window with its outages bridged by dead reckoning of an IMU, at its
    samples: the first of ``imus`` ((samples, is_mems) pairs: the reference IMU, then the
    MEMS corrected with the current coefficients) that covers the outage without a gap of
    its own. Inside an outage, linear interpolation of attitude and velocity would put the
    Earth rate into the wrong body axes (a turn during a 30 s outage: up to 10 deg/h) and
    start the keyframes' poses far off. The filled samples are never observations: the
    reference factors use only keyframes that sit on real reference samples."""
    gaps = outages(ref.time_s, spacing_s)
    q_mount = transform.euler_to_quat(*meta.mounting_rpy_rad)
    arm = np.asarray(meta.lever_arm_m, float)
    pieces = []
    for t_a, t_b in gaps:
        chosen = None
        for imu, is_mems in imus:
            # its samples inside the outage, plus one on each side: no gap of its own
            i0 = int(np.searchsorted(imu.time_s, t_a, side="right"))
            i1 = int(np.searchsorted(imu.time_s, t_b, side="left"))   # strictly inside
            if i1 - i0 < 3 or i0 < 1 or i1 >= imu.time_s.size:
                continue
            t = imu.time_s[i0 - 1:i1 + 1]
            if np.diff(t).max() <= increments.GAP_FACTOR * increments.sample_spacing(t):
                chosen = (imu, is_mems)
                break
        if chosen is None:
            continue
        imu, imu_is_mems = chosen
        k = int(np.searchsorted(ref.time_s, t_a))
        q0, lat, lon, h = ref.quat_bn[k], ref.lat_rad[k], ref.lon_rad[k], ref.height_m[k]
        if imu_is_mems:           # start at the MEMS sensor, in its axes
            lat, lon, h = transform.ned_offset_to_geodetic(lat, lon, h,
                                                           transform.quat_rotate(q0, arm))
            q0 = transform.quat_mult(q0, q_mount)
        # sample i0-1 is the coning 'previous sample' of the first step
        sol = strapdown.integrate(
            strapdown.NavState(t_a, float(lat), float(lon), float(h), ref.vel_ned_m_s[k], q0),
            np.concatenate([[t_a], imu.time_s[i0:i1]]), imu.dtheta_rad[i0 - 1:i1],
            imu.dvel_m_s[i0 - 1:i1], vertical="free")
        q, la, lo, hh = sol.quat_bn[1:], sol.lat_rad[1:], sol.lon_rad[1:], sol.height_m[1:]
        if imu_is_mems:           # back to the reference point and body
            q = transform.quat_mult(q, transform.quat_conj(q_mount))
            la, lo, hh = transform.ned_offset_to_geodetic(la, lo, hh,
                                                          -transform.quat_rotate(q, arm))
        pieces.append((sol.time_s[1:], la, lo, hh, sol.vel_ned_m_s[1:], q))
    if not pieces:
        return ref
    t_all = np.concatenate([ref.time_s] + [p[0] for p in pieces])
    order = np.argsort(t_all, kind="mergesort")

    def cat(i, own):
        return np.concatenate([own] + [p[i] for p in pieces])[order]

    def sig(v):            # never used as observations: the neighbours' values
        return None if v is None else np.stack(
            [np.interp(t_all[order], ref.time_s, v[:, j]) for j in range(3)], -1)

    return ReferenceNav(t_all[order], cat(1, ref.lat_rad), cat(2, ref.lon_rad),
                        cat(3, ref.height_m), cat(4, ref.vel_ned_m_s), cat(5, ref.quat_bn),
                        sig(ref.pos_sigma_m), sig(ref.vel_sigma_m_s), sig(ref.att_sigma_rad))


def mems_pose_in_ecef(state: dict[str, np.ndarray], meta: LogMetadata):
    """MEMS sensor attitude (body to ECEF), position and velocity (ECEF) from the reference
    state dict (lat_rad, lon_rad, height_m, vel_ned_m_s, quat_bn)."""
    c_ne = np.swapaxes(transform.dcm_ecef_to_ned(state["lat_rad"], state["lon_rad"]), -1, -2)
    c_bn_ref = transform.quat_to_dcm(state["quat_bn"])
    c_mount = transform.euler_to_dcm(*meta.mounting_rpy_rad)      # MEMS -> reference body
    rot_be = c_ne @ c_bn_ref @ c_mount
    pos_ref = transform.geodetic_to_ecef(state["lat_rad"], state["lon_rad"], state["height_m"])
    lever_e = np.einsum("kij,kj->ki", c_ne @ c_bn_ref, np.broadcast_to(meta.lever_arm_m,
                                                                        pos_ref.shape))
    vel_e = np.einsum("kij,kj->ki", c_ne, state["vel_ned_m_s"])
    return rot_be, pos_ref + lever_e, vel_e, c_ne


def _ned_cov(sig: np.ndarray | None, default, n: int) -> np.ndarray:
    s = np.tile(np.asarray(default, float), (n, 1)) if sig is None else sig
    return np.einsum("ki,ij->kij", s**2, np.eye(3))


def window(ref: ReferenceNav, t0: float, t1: float, margin: int = 2) -> ReferenceNav:
    """The reference samples around [t0, t1] (views): interpolating columns of the whole
    record would copy it on every chunk of a stream."""
    lo, hi = np.searchsorted(ref.time_s, [t0, t1])
    sl = slice(max(lo - margin, 0), min(hi + margin, ref.time_s.size))
    return ReferenceNav(**{k: None if v is None else v[sl] for k, v in ref.__dict__.items()})


def reference_at_keyframes(ref: ReferenceNav, meta: LogMetadata, times: np.ndarray,
                           cfg, rate_b: np.ndarray | None = None) -> ReferenceAtKeyframes:
    """Reference at keyframe times for the MEMS sensor. rate_b (K, 3): MEMS body rate
    relative to Earth, rad/s, for the lever-arm velocity ``omega x l``."""
    ref = window(ref, times[0], times[-1])
    state = interpolate_reference(ref, times)
    rot_be, pos_e, vel_e, c_ne = mems_pose_in_ecef(state, meta)
    n = times.size

    def at(sig):
        if sig is None:
            return None
        return np.stack([np.interp(times, ref.time_s, sig[:, j]) for j in range(3)], axis=-1)

    pos_ned = _ned_cov(at(ref.pos_sigma_m), cfg.reference.pos.default_sigma, n)
    vel_ned = _ned_cov(at(ref.vel_sigma_m_s), cfg.reference.vel.default_sigma, n)
    # roll/pitch/heading sigmas, used as small-angle errors about N, E, D
    att_ned = _ned_cov(at(ref.att_sigma_rad), cfg.reference.att.default_sigma, n)
    c_eb = np.swapaxes(rot_be, -1, -2)
    to_b = c_eb @ c_ne
    att_cov_b = to_b @ att_ned @ np.swapaxes(to_b, -1, -2)
    pos_cov_b = to_b @ pos_ned @ np.swapaxes(to_b, -1, -2)
    vel_cov_e = c_ne @ vel_ned @ np.swapaxes(c_ne, -1, -2)
    att_cov_e = c_ne @ att_ned @ np.swapaxes(c_ne, -1, -2)
    pos_cov_e = c_ne @ pos_ned @ np.swapaxes(c_ne, -1, -2)
    if rate_b is not None and np.any(meta.lever_arm_m != 0.0):
        arm_mems = transform.euler_to_dcm(*meta.mounting_rpy_rad).T @ meta.lever_arm_m
        vel_e = vel_e + np.einsum("kij,kj->ki", rot_be, np.cross(rate_b, arm_mems))
    g_ned = earth.gravity_ned(state["lat_rad"], state["height_m"])
    g_e = np.einsum("kij,kj->ki", c_ne, g_ned)
    # the preintegration of interval k uses the mean of the gravity at its two ends: the
    # gravity vector turns by v/R (3e-6 rad/s at 20 m/s) as the car moves over the Earth
    g_e[:-1] = 0.5 * (g_e[:-1] + g_e[1:])
    return ReferenceAtKeyframes(rot_be, pos_e, vel_e, att_cov_b, pos_cov_b, vel_cov_e, g_e,
                                att_cov_e, pos_cov_e, c_ne)


def rotation_in_window(imu: ImuSamples, ref: ReferenceNav, meta: LogMetadata,
                       times: np.ndarray, margin_s: float) -> np.ndarray:
    """(K,) rad: how far the IMU turned relative to the Earth over [t - margin, t + margin]
    around each of ``times``: |sum of dtheta - Earth rate in body axes * dt| (the sensor's
    own bias included: 0.01 deg/h is 2e-7 rad in 4 s for a navigation-grade IMU). NaN where
    the IMU does not cover the window."""
    lo_t, hi_t = times[0] - margin_s, times[-1] + margin_s
    a, b = np.searchsorted(imu.time_s, [lo_t, hi_t])
    a, b = max(a - 1, 0), min(b + 1, imu.time_s.size)
    t = imu.time_s[a:b]
    out = np.full(times.size, np.nan)
    if t.size < 3:
        return out
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0]))
    we_b, _ = earth_terms_in_body(ref, meta, t)
    rel = imu.dtheta_rad[a:b] - we_b * dt[:, None]
    cum = np.vstack([np.zeros(3), np.cumsum(rel, axis=0)])
    # samples whose intervals (t_i - dt_i, t_i] lie inside the window
    i0 = np.searchsorted(t, times - margin_s, side="right")
    i1 = np.searchsorted(t, times + margin_s, side="right")
    ok = (times - margin_s >= t[0]) & (times + margin_s <= t[-1])
    out[ok] = np.linalg.norm(cum[i1[ok]] - cum[i0[ok]], axis=1)
    return out


def at_rest(ref: ReferenceNav, times: np.ndarray, speed_m_s: float, margin_s: float,
            max_turn_rad: float, rotation_rad: np.ndarray | None = None,
            max_rotation_rad: float = np.inf) -> np.ndarray:
    """(K,) bool: the car stands at keyframe ``times`` (s) by the reference: every reference
    sample within ``margin_s`` has a horizontal speed below ``speed_m_s`` (m/s), and the
    reference attitude turns by less than ``max_turn_rad`` from the first of them to the
    last; with ``rotation_rad`` (rotation_in_window of the reference IMU), that is also
    below ``max_rotation_rad``. A window the reference does not cover entirely is not at
    rest."""
    ref = window(ref, times[0] - margin_s, times[-1] + margin_s)
    t = ref.time_s
    if t.size < 2:
        return np.zeros(times.size, bool)
    moving = np.hypot(ref.vel_ned_m_s[:, 0], ref.vel_ned_m_s[:, 1]) >= speed_m_s
    cum = np.concatenate([[0], np.cumsum(moving)])
    lo = np.searchsorted(t, times - margin_s, side="left")
    hi = np.searchsorted(t, times + margin_s, side="right")        # samples lo..hi-1
    covered = (times - margin_s >= t[0]) & (times + margin_s <= t[-1]) & (hi - lo >= 2)
    lo_c, hi_c = np.clip(lo, 0, t.size - 1), np.clip(hi - 1, 0, t.size - 1)
    q0, q1 = ref.quat_bn[lo_c], ref.quat_bn[hi_c]
    # rotation angle between the two attitudes: 2 acos |<q0, q1>|
    dot = np.clip(np.abs(np.sum(q0 * q1, axis=1)), 0.0, 1.0)
    turn = 2.0 * np.arccos(dot)
    rest = covered & (cum[hi] - cum[lo] == 0) & (turn < max_turn_rad)
    if rotation_rad is not None:
        rest &= np.nan_to_num(rotation_rad, nan=np.inf) < max_rotation_rad
    return rest


@dataclass
class AttitudeErrors:
    """The reference's attitude error at keyframe times as estimated by the smoother,
    ``eps_n`` (K, 3) rad: a rotation of its NED frame, C_bn_ref = Exp(eps_n) C_bn."""

    time_s: np.ndarray
    eps_n: np.ndarray


def earth_terms_in_body(ref: ReferenceNav, meta: LogMetadata, mems_time_s: np.ndarray,
                        att_err: AttitudeErrors | None = None):
    """Per MEMS sample: Earth rate (rad/s) and Coriolis acceleration 2 w_ie x v (m/s^2) in
    MEMS body axes, evaluated at the reference rate and interpolated to the samples.

    The body axes are the reference attitude's, or, with ``att_err`` (the reference's
    attitude error as estimated by the smoother), the estimated attitude's: a heading error
    of 2e-4 rad turns 1.5e-8 rad/s (0.003 deg/h) of Earth rate into the wrong axis."""
    ref = window(ref, mems_time_s[0], mems_time_s[-1])
    c_mount = transform.euler_to_dcm(*meta.mounting_rpy_rad)
    if att_err is None:
        eps = np.zeros((ref.time_s.size, 3))
    else:
        eps = np.stack([np.interp(ref.time_s, att_err.time_s, att_err.eps_n[:, j])
                        for j in range(3)], axis=-1)
    return earth_terms_body(ref.time_s, np.ascontiguousarray(ref.quat_bn), ref.lat_rad,
                            np.ascontiguousarray(ref.vel_ned_m_s), c_mount, eps, earth.RATE,
                            np.ascontiguousarray(mems_time_s, dtype=float))


def reference_imu_for_mems(ref_imu: ImuSamples, ref: ReferenceNav, meta: LogMetadata,
                           kf_time_s: np.ndarray, att_err: AttitudeErrors | None,
                           spacing_s: float):
    """The reference IMU's samples between keyframes kf_time_s, split at the keyframe
    instants (memscal.nav.increments: each interval holds exactly its own motion, whatever
    the phase of the two streams), as the MEMS sensor would see them if it were perfect:
    rotated into MEMS axes, with the lever arm's ``domega/dt x l + omega x (omega x l)``
    added to the velocity increments, and Earth rate and Coriolis removed as for the MEMS
    data. Returns (dtheta, dvel, dt, idx, ok): increments (n, 3), sample lengths (n,), the
    sample index of each keyframe (sample 0 is only the coning 'previous sample'), and per
    interval whether the reference IMU covers it without a gap. ``spacing_s``: the stream's
    median spacing (measured once: each chunk of a streamed log taking the median of the
    whole stream made the cost quadratic in its length)."""
    first_dt = 1.0 / meta.reference_imu_rate_hz if meta.reference_imu_rate_hz else spacing_s
    sp = increments.split_at(ref_imu.time_s, ref_imu.dtheta_rad, ref_imu.dvel_m_s, first_dt,
                             kf_time_s, increments.GAP_FACTOR * spacing_s)
    t, dth, dv, dt = sp.time_s, sp.dtheta_rad, sp.dvel_m_s.copy(), sp.dt_s
    arm = np.asarray(meta.lever_arm_m, float)
    if np.any(arm != 0.0):
        w = dth / np.maximum(dt, 1e-9)[:, None]
        if dt[0] <= 0.0 and t.size > 1:
            w[0] = w[1]
        dw = np.gradient(w, t, axis=0) if t.size > 2 else np.zeros_like(w)
        dw[~np.isfinite(dw)] = 0.0
        dv += (np.cross(dw, arm) + np.cross(w, np.cross(w, arm))) * dt[:, None]
    c_mount = transform.euler_to_dcm(*meta.mounting_rpy_rad)
    dth = dth @ c_mount                   # rows: C_mount^T x, reference body -> MEMS axes
    dv = dv @ c_mount
    we_b, ac_b = earth_terms_in_body(ref, meta, t, att_err)
    return (dth - we_b * dt[:, None], dv - ac_b * dt[:, None], dt, sp.index,
            ~sp.interval_has_gap())
