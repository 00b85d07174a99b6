"""The coarse stage of a calibration from a broad prior: gyro and accelerometer biases from
the log's longest standstill, where the MEMS must measure the Earth rate and the reaction
to gravity in its own axes (the reference attitude, moved to the MEMS axes by the declared
mounting, says which way they point).

They start the smoother's linearization (memscal.graph.smoother), not its prior: a unit with
biases of degrees per second, linearized at zero, would preintegrate 1e-2 rad of error per
second into every factor and take many passes to converge (or none). What a standstill
cannot separate -- the scale factors' share of gravity -- stays in the accelerometer biases
here and is sorted out by the solve.

The mounting (``calibrate --estimate ...,mounting``) is found before them, from the motion:
the rotation that best takes the reference's rotations and velocity changes over 1-s
intervals (body axes) to the MEMS's (its axes) -- Wahba's problem on both sets of vectors,
each centred (the constant biases drop out) and weighted to equal total weight. A car drive
determines it: yaw rates give the z axis, braking and cornering x and y. Any rotation,
180-degree flips included; what remains (tenths of a degree: scale errors, lever arm, the
first-order use of 1-s sums) is the smoother's small mounting rotation (memscal.mounting).

Public names: COARSE_MIN_GYRO_SIGMA_RAD_S, MOUNT_MIN_SPREAD, coarse_mounting, coarse_biases,
needs_coarse.
"""

from __future__ import annotations

import numpy as np

from memscal.io.records import ImuSamples, LogMetadata, ReferenceNav
from memscal.nav import earth
from memscal.nav.interpolate import interpolate_reference

#: The coarse stage runs where the prior's gyro-bias sigma exceeds this (0.01 deg/s): with a
#: tighter prior, linearizing at the prior mean is already close enough.
COARSE_MIN_GYRO_SIGMA_RAD_S = np.deg2rad(0.01)
#: The mounting needs motion in two directions at least: the second singular value of the
#: Wahba attitude profile matrix above this fraction of the first.
MOUNT_MIN_SPREAD = 0.02
#: Length of the mounting stage's intervals, s.
MOUNT_INTERVAL_S = 1.0


def coarse_mounting(mems: ImuSamples, ref: ReferenceNav | None, meta: LogMetadata
                    ) -> dict | None:
    """{"rpy_rad", "c_mount" (MEMS -> reference body), "declared_rpy_rad", "change_deg",
    "intervals", "spread", "residual_fraction" {gyro, accel}} from the motion in the data;
    None where the log does not move in two directions (or is too short)."""
    from memscal import mounting as mt
    from memscal.nav import transform
    from memscal.nav.epochs import outages

    if ref is None or len(ref) < 3 or mems.time_s.size < 100:
        return None
    t0, t1 = max(mems.time_s[0], ref.time_s[0]), min(mems.time_s[-1], ref.time_s[-1])
    edges = np.arange(t0, t1, MOUNT_INTERVAL_S)
    if edges.size < 30:
        return None
    ok = np.ones(edges.size - 1, bool)
    for times in (ref.time_s, mems.time_s):
        spacing = float(np.median(np.diff(times)))
        for a, b in outages(times, spacing):
            ok &= (edges[1:] <= a) | (edges[:-1] >= b)
    state = interpolate_reference(ref, edges)
    c_bn = transform.quat_to_dcm(state["quat_bn"])                    # body -> NED
    rel = np.einsum("kji,kjl->kil", c_bn[:-1], c_bn[1:])             # C_k^T C_k+1
    theta_ref = np.array([mt.rotation_error(np.eye(3), r) for r in rel])    # body axes
    dt = np.diff(edges)
    g_n = earth.gravity_ned(state["lat_rad"][:-1], state["height_m"][:-1])
    dv_n = np.diff(state["vel_ned_m_s"], axis=0) - g_n * dt[:, None]
    c_mid = np.einsum("kij,kjl->kil", c_bn[:-1],
                      np.array([mt.exp_rotation(0.5 * v) for v in theta_ref]))
    dv_ref = np.einsum("kji,kj->ki", c_mid, dv_n)                      # body axes, m/s
    w = theta_ref / dt[:, None]                                        # moved to the sensor
    arm = np.asarray(meta.lever_arm_m, float)
    dv_ref += np.cross(w, np.cross(w, arm)) * dt[:, None]
    cum_th = np.vstack([np.zeros(3), np.cumsum(mems.dtheta_rad, axis=0)])
    cum_dv = np.vstack([np.zeros(3), np.cumsum(mems.dvel_m_s, axis=0)])
    idx = np.searchsorted(mems.time_s, edges, side="right")
    theta_mems, dv_mems = np.diff(cum_th[idx], axis=0), np.diff(cum_dv[idx], axis=0)
    sets = [(theta_ref[ok], theta_mems[ok]), (dv_ref[ok], dv_mems[ok])]
    if ok.sum() < 30:
        return None
    prof = np.zeros((3, 3))
    for body, sensor in sets:
        b, a = body - body.mean(axis=0), sensor - sensor.mean(axis=0)
        prof += b.T @ a / max(float(np.sum(b * b)), 1e-30)
    u, sv, vt = np.linalg.svd(prof)
    spread = float(sv[1] / max(sv[0], 1e-30))
    if spread < MOUNT_MIN_SPREAD:
        return None
    c = u @ np.diag([1.0, 1.0, np.linalg.det(u) * np.linalg.det(vt)]) @ vt
    resid = {}
    for name, (body, sensor) in zip(("gyro", "accel"), sets, strict=True):
        b, a = body - body.mean(axis=0), sensor - sensor.mean(axis=0)
        resid[name] = float(np.sqrt(np.sum((b - a @ c.T) ** 2) / max(np.sum(b * b), 1e-30)))
    c_dec = transform.euler_to_dcm(*meta.mounting_rpy_rad)
    change = float(np.degrees(np.linalg.norm(mt.rotation_error(c_dec, c))))
    return {"rpy_rad": np.asarray(transform.dcm_to_euler(c), float), "c_mount": c,
            "declared_rpy_rad": np.asarray(meta.mounting_rpy_rad, float),
            "change_deg": change, "intervals": int(ok.sum()), "spread": spread,
            "residual_fraction": resid}


def coarse_biases(mems: ImuSamples, ref: ReferenceNav | None, meta: LogMetadata
                  ) -> dict | None:
    """{"gyro_bias_rad_s", "accel_bias_m_s2" (MEMS axes), "span_s"} from the longest
    standstill of the MEMS data (memscal.noise.static.static_spans, with the reference's
    speed) during which the reference has an attitude; None without one."""
    from memscal.graph import problem
    from memscal.noise.static import static_spans

    if ref is None or len(ref) < 2 or mems.time_s.size < 100:
        return None
    dt = 1.0 / meta.mems_rate_hz
    speed = np.hypot(ref.vel_ned_m_s[:, 0], ref.vel_ned_m_s[:, 1])
    for a, b in static_spans(mems.time_s, mems.dtheta_rad, mems.dvel_m_s, dt, ref.time_s,
                             speed):
        if a < ref.time_s[0] or b > ref.time_s[-1]:
            continue
        k0, k1 = np.searchsorted(mems.time_s, [a, b])
        span = float(mems.time_s[k1 - 1] - mems.time_s[k0]) + dt
        rate_b = mems.dtheta_rad[k0:k1].sum(axis=0) / span
        force_b = mems.dvel_m_s[k0:k1].sum(axis=0) / span
        mid = np.array([0.5 * (a + b)])
        state = interpolate_reference(problem.window(ref, a, b), mid)
        rot_be, _, _, c_ne = problem.mems_pose_in_ecef(state, meta)
        c_eb = rot_be[0].T
        w_ie_b = c_eb @ np.array([0.0, 0.0, earth.RATE])
        g_n = earth.gravity_ned(state["lat_rad"], state["height_m"])[0]
        f_b = -c_eb @ (c_ne[0] @ g_n)          # at rest the specific force is -g
        return {"gyro_bias_rad_s": rate_b - w_ie_b, "accel_bias_m_s2": force_b - f_b,
                "span_s": [float(a), float(b)]}
    return None


def needs_coarse(prior_gyro_bias_sigma_rad_s: np.ndarray) -> bool:
    """Whether a prior is broad enough for the coarse stage to matter."""
    return bool(np.max(prior_gyro_bias_sigma_rad_s) > COARSE_MIN_GYRO_SIGMA_RAD_S)
