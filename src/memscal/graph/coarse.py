"""The coarse stage of a calibration from a broad prior: gyro and accelerometer biases from
the log's longest standstill, where the MEMS must measure the Earth rate and the reaction
to gravity in its own axes (the reference attitude, moved to the MEMS axes by the declared
mounting, says which way they point).

They start the smoother's linearization (memscal.graph.smoother), not its prior: a unit with
biases of degrees per second, linearized at zero, would preintegrate 1e-2 rad of error per
second into every factor and take many passes to converge (or none). What a standstill
cannot separate -- the scale factors' share of gravity -- stays in the accelerometer biases
here and is sorted out by the solve.

Public names: COARSE_MIN_GYRO_SIGMA_RAD_S, coarse_biases, needs_coarse.
"""

from __future__ import annotations

import numpy as np

from memscal.io.records import ImuSamples, LogMetadata, ReferenceNav
from memscal.nav import earth
from memscal.nav.interpolate import interpolate_reference

#: The coarse stage runs where the prior's gyro-bias sigma exceeds this (0.01 deg/s): with a
#: tighter prior, linearizing at the prior mean is already close enough.
COARSE_MIN_GYRO_SIGMA_RAD_S = np.deg2rad(0.01)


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
        rot_eb, _, _, c_en = problem.mems_pose_in_ecef(state, meta)
        c_be = rot_eb[0].T
        w_ie_b = c_be @ np.array([0.0, 0.0, earth.RATE])
        g_n = earth.gravity_ned(state["lat_rad"], state["height_m"])[0]
        f_b = -c_be @ (c_en[0] @ g_n)          # at rest the specific force is -g
        return {"gyro_bias_rad_s": rate_b - w_ie_b, "accel_bias_m_s2": force_b - f_b,
                "span_s": [float(a), float(b)]}
    return None


def needs_coarse(prior_gyro_bias_sigma_rad_s: np.ndarray) -> bool:
    """Whether a prior is broad enough for the coarse stage to matter."""
    return bool(np.max(prior_gyro_bias_sigma_rad_s) > COARSE_MIN_GYRO_SIGMA_RAD_S)
