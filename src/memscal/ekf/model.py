"""Error-state model of the calibration Kalman filter: state layout, linearized error dynamics
(the paper's eq. 5, ``dx/dt = A(t) x + G(t) xi``) discretized over one update interval, and
the observation matrices of the paper's observations Z_K (position), Z_V (velocity), Z_Theta
(angle increments) and Z_Va (velocity increments).

Conventions (all errors are *estimate minus truth*, SI units):

- attitude: psi-angle error resolved in NED, ``C_bn_hat = (I + [psi x]) C_bn`` (rad), i.e.
  the small rotation from the true to the computed navigation frame (Groves 2013, eq. 5.109);
- position: NED metres, ``dp = [(lat_hat - lat)(M + h), (lon_hat - lon)(N + h) cos(lat),
  -(h_hat - h)]``; velocity: NED m/s;
- sensor errors are the errors *remaining in the corrected increments* (docs/coefficients.md
  model with the current estimates removed): ``w_c = w + dbg + bg_gm + dKg w + n_g`` and
  ``f_c = f + dba + ba_gm + dKa f + n_a`` in sensor axes. ``dK`` is stored row-major
  (``dK[i, j]`` at offset ``3 i + j``; diagonal = scale factors, off-diagonal = the paper's
  skews ``dxy = K[0, 1]`` ... eq. 1). How they fold into the coefficients file is in
  ``fold_calibration``.

Error dynamics (Groves eq. 14.64-14.66 with NED-metre position error)::

    psi'  = -w_in x psi - dw_in(dp, dv) + C_bn (dbg + bg_gm + dKg w_ib + n_g)
    dv'   = -(C_bn f) x psi + v x (2 dw_ie + dw_en) - (2 w_ie + w_en) x dv + dg(dp_D)
            + C_bn (dba + ba_gm + dKa f + n_a)
    dp'   = dv + (transport terms of order v / R)
    b_gm' = -A b_gm + G w                                  (first-order Gauss-Markov, eq. 6)

The discrete transition over an update interval is the product of sub-step transitions
``Phi = I + F dt + F^2 dt^2 / 2`` with F evaluated at the sub-step's mean state; the coupling
of the calibration states into attitude and velocity is integrated sample by sample
(``sum C_bn(k) dtheta_k``, ``sum C_bn(k) (x) dtheta_k^T``), so it stays exact to first order
while the car turns.

State layout (``N_STATE = 55`` permanent + ``N_TEMP = 15`` per-interval states):

=====  ==========  =====================================================================
index  name        meaning
=====  ==========  =====================================================================
0-2    psi         attitude error, NED, rad                       (paper: x_q)
3-5    bg_gm       gyro Gauss-Markov drift residual, rad/s         (x_omega)
6-8    dp          position error, NED, m                          (x_p)
9-11   dv          velocity error, NED, m/s                        (x_V)
12-14  ba_gm       accelerometer Gauss-Markov offset residual, m/s^2 (x_a)
15-17  bg          systematic gyro drift residual, rad/s           (x_dtheta)
18-26  Kg          gyro scale factors and skews, row-major         (x_dtheta, eq. 1)
27-29  ba          systematic accelerometer bias residual, m/s^2   (x_da)
30-38  Ka          accelerometer scale factors and skews           (x_da)
39-41  ref_bg      reference-IMU gyro bias, rad/s                  (nuisance, not in paper)
42-44  ref_ba      reference-IMU accelerometer bias, m/s^2         (nuisance)
45-47  ref_dp      reference position error, NED m, Gauss-Markov   (nuisance)
48-50  ref_dv      reference velocity error, NED m/s, Gauss-Markov (nuisance)
51-53  ref_datt    reference roll, pitch, heading error, rad, GM   (nuisance)
54     tau         MEMS-to-reference time offset residual, s: a MEMS sample stamped t
                   holds the motion of reference time t + tau (an apparent bias of
                   tau dw/dt and tau df/dt over each interval)
55-57  nu_g        integral of MEMS gyro white noise over the interval, body, rad   (temp)
58-60  nu_a        integral of MEMS accel white noise over the interval, body, m/s  (temp)
61-63  w_dv        reference-velocity GM driving noise over the interval, m/s      (temp)
64-66  w_datt      reference-attitude GM driving noise over the interval, rad      (temp)
67-69  dv_start    velocity error at the interval start (a clone), NED m/s          (temp)
=====  ==========  =====================================================================

The temporary states make the correlation between the white sensor noise that drives the
navigation errors and the same noise inside Z_Theta/Z_Va exact (and likewise for the
reference's GM errors inside derived increments), and the clone of the velocity error at the
interval start makes the derived velocity-increment observation exact; they exist from the
start of an interval to the end of its updates and are then marginalized out.

Public names: N_STATE, N_TEMP, N_AUG, PSI, BG_GM, DP, DV, BA_GM, BG, KG, BA, KA, REF_BG,
REF_BA, REF_DP, REF_DV, REF_DATT, TAU, NU_G, NU_A, W_DV, W_DATT, DV_START, NAV, CAL, STATE_NAMES,
CAL_NAMES, SensorNoise, nav_error_matrices, IntervalKinematics, interval_transition,
euler_error_to_ned, fold_calibration, calibration_jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from memscal.coefficients import COEFFICIENT_NAMES
from memscal.nav import earth
from memscal.nav._kernels import quat_dcm_into

PSI = slice(0, 3)
BG_GM = slice(3, 6)
DP = slice(6, 9)
DV = slice(9, 12)
BA_GM = slice(12, 15)
BG = slice(15, 18)
KG = slice(18, 27)
BA = slice(27, 30)
KA = slice(30, 39)
REF_BG = slice(39, 42)
REF_BA = slice(42, 45)
REF_DP = slice(45, 48)
REF_DV = slice(48, 51)
REF_DATT = slice(51, 54)
TAU = slice(54, 55)
NU_G = slice(55, 58)
NU_A = slice(58, 61)
W_DV = slice(61, 64)
W_DATT = slice(64, 67)
DV_START = slice(67, 70)

#: Navigation part with dynamics (psi, bg_gm, dp, dv, ba_gm).
NAV = slice(0, 15)
#: Calibration part (bg, Kg, ba, Ka): what the coefficients file carries.
CAL = slice(15, 39)
N_STATE = 55
N_TEMP = 15
N_AUG = N_STATE + N_TEMP

_A = earth.A
_E2 = earth.E2
_FL = earth.F
_RATE = earth.RATE
_GE = earth.GE
_KS = earth.K_SOMIGLIANA
_MR = earth.M_RATIO

_AX = ("x", "y", "z")
_NED = ("n", "e", "d")


def _names() -> list[str]:
    out = [f"psi_{a}" for a in _NED] + [f"bg_gm_{a}" for a in _AX]
    out += [f"dp_{a}" for a in _NED] + [f"dv_{a}" for a in _NED]
    out += [f"ba_gm_{a}" for a in _AX] + [f"bg_{a}" for a in _AX]
    out += [f"Kg_{a}{b}" for a in _AX for b in _AX] + [f"ba_{a}" for a in _AX]
    out += [f"Ka_{a}{b}" for a in _AX for b in _AX]
    out += [f"ref_bg_{a}" for a in _AX] + [f"ref_ba_{a}" for a in _AX]
    out += [f"ref_dp_{a}" for a in _NED] + [f"ref_dv_{a}" for a in _NED]
    out += ["ref_droll", "ref_dpitch", "ref_dheading", "time_offset"]
    out += [f"nu_g_{a}" for a in _AX] + [f"nu_a_{a}" for a in _AX]
    out += [f"w_dv_{a}" for a in _NED] + ["w_droll", "w_dpitch", "w_dheading"]
    out += [f"dv_start_{a}" for a in _NED]
    return out


#: Names of the N_AUG states (the first N_STATE are permanent).
STATE_NAMES: tuple[str, ...] = tuple(_names())
#: Names of the 24 calibration states, in the order of ``CAL``.
CAL_NAMES: tuple[str, ...] = STATE_NAMES[CAL]


def _coefficient_name(state: str) -> str:
    """A calibration state's coefficient name (memscal.coefficients): bg_x ->
    gyro.bias[0], Ka_yz -> accel.matrix[1][2]."""
    kind, axes = state.split("_")
    sensor = "gyro" if kind[-1] == "g" else "accel"
    idx = "".join(f"[{_AX.index(a)}]" for a in axes)
    return f"{sensor}.{'bias' if kind[0] == 'b' else 'matrix'}{idx}"


#: The calibration states' coefficient names, in the order of ``CAL``.
CAL_COEFFICIENT_NAMES: tuple[str, ...] = tuple(_coefficient_name(n) for n in CAL_NAMES)
#: Indices into ``CAL`` in memscal.coefficients.COEFFICIENT_NAMES order (a covariance of
#: the calibration states, permuted by these, is in the order of every other estimate).
TO_COEFFICIENT_ORDER: tuple[int, ...] = tuple(CAL_COEFFICIENT_NAMES.index(n)
                                              for n in COEFFICIENT_NAMES)


@dataclass
class SensorNoise:
    """Random model of the MEMS unit used by the filter (per axis, SI units).

    gyro_arw: angle random walk, rad/sqrt(s); accel_vrw: velocity random walk, m/s/sqrt(s);
    gyro_gm_a, accel_gm_a: Gauss-Markov drift coefficient A = 1/tau, 1/s;
    gyro_gm_sigma, accel_gm_sigma: steady-state sigma (rad/s, m/s^2); the driving noise
    intensity is G^2 = 2 A sigma^2 (eq. 6).
    """

    gyro_arw: np.ndarray
    accel_vrw: np.ndarray
    gyro_gm_a: np.ndarray
    gyro_gm_sigma: np.ndarray
    accel_gm_a: np.ndarray
    accel_gm_sigma: np.ndarray


@njit(cache=True)
def _dgravity_dh(lat, h):  # pragma: no cover - compiled
    """d|g|/dh of normal gravity (memscal.nav.earth.normal_gravity), 1/s^2 (negative)."""
    s2 = math.sin(lat) ** 2
    g0 = _GE * (1.0 + _KS * s2) / math.sqrt(1.0 - _E2 * s2)
    return g0 * (-2.0 / _A * (1.0 + _FL + _MR - 2.0 * _FL * s2) + 6.0 * h / _A**2)


@njit(cache=True)
def _skew_into(out, r0, c0, sign, v0, v1, v2):  # pragma: no cover - compiled
    out[r0, c0 + 1] += -sign * v2
    out[r0, c0 + 2] += sign * v1
    out[r0 + 1, c0] += sign * v2
    out[r0 + 1, c0 + 2] += -sign * v0
    out[r0 + 2, c0] += -sign * v1
    out[r0 + 2, c0 + 1] += sign * v0


@njit(cache=True)
def _nav_f(lat, h, vel, f_n, c, ga, aa, f):  # pragma: no cover - compiled
    """Fill f (15, 15) with the error dynamics at one state; see nav_error_matrices."""
    f[:, :] = 0.0
    sl = math.sin(lat)
    cl = math.cos(lat)
    tl = sl / cl
    x = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(x)
    rm = rn * (1.0 - _E2) / x + h
    rn = rn + h
    vn, ve, vd = vel[0], vel[1], vel[2]
    wie0, wie2 = _RATE * cl, -_RATE * sl
    wen0, wen1, wen2 = ve / rn, -vn / rm, -ve * tl / rn
    # d w_ie / dp, d w_en / dp (NED metres), d w_en / dv
    wie_p = np.zeros((3, 3))
    wie_p[0, 0] = -_RATE * sl / rm
    wie_p[2, 0] = -_RATE * cl / rm
    wen_p = np.zeros((3, 3))
    wen_p[0, 2] = ve / rn**2
    wen_p[1, 2] = -vn / rm**2
    wen_p[2, 0] = -ve / (rn * cl**2 * rm)
    wen_p[2, 2] = -ve * tl / rn**2
    wen_v = np.zeros((3, 3))
    wen_v[0, 1] = 1.0 / rn
    wen_v[1, 0] = -1.0 / rm
    wen_v[2, 1] = -tl / rn
    # psi row
    _skew_into(f, 0, 0, -1.0, wie0 + wen0, wen1, wie2 + wen2)
    for a in range(3):
        for b in range(3):
            f[a, 3 + b] = c[a, b]
            f[a, 6 + b] = -(wie_p[a, b] + wen_p[a, b])
            f[a, 9 + b] = -wen_v[a, b]
            f[9 + a, 12 + b] = c[a, b]
        f[3 + a, 3 + a] = -ga[a]
        f[12 + a, 12 + a] = -aa[a]
        f[6 + a, 9 + a] = 1.0
    # position transport terms
    f[6, 6] = -vd / rm
    f[6, 8] = vn / rm
    f[7, 6] = ve * tl / rm
    f[7, 7] = -vd / rn - vn * tl / rm
    f[7, 8] = ve / rn
    # velocity row: -[f_n x] psi, [v x](2 dw_ie + dw_en), [v x] dw_en/dv - [(2 w_ie + w_en) x]
    _skew_into(f, 9, 0, -1.0, f_n[0], f_n[1], f_n[2])
    sv = np.zeros((3, 3))
    _skew_into(sv, 0, 0, 1.0, vn, ve, vd)
    for a in range(3):
        for b in range(3):
            acc_p = 0.0
            acc_v = 0.0
            for k in range(3):
                acc_p += sv[a, k] * (2.0 * wie_p[k, b] + wen_p[k, b])
                acc_v += sv[a, k] * wen_v[k, b]
            f[9 + a, 6 + b] = acc_p
            f[9 + a, 9 + b] = acc_v
    _skew_into(f, 9, 9, -1.0, 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2)
    f[11, 8] += -_dgravity_dh(lat, h)        # dg_D / dp_D = -dg/dh  (dp_D = -dh)


def nav_error_matrices(lat, h, vel, f_n, c_bn, gyro_gm_a, accel_gm_a) -> np.ndarray:
    """Continuous-time error dynamics F of the navigation part (15 x 15) for S states.

    lat, h: (S,) rad, m; vel: (S, 3) NED m/s; f_n: (S, 3) specific force in NED, m/s^2;
    c_bn: (S, 3, 3) body-to-NED DCM (a sub-step mean); gyro_gm_a, accel_gm_a: (3,) 1/s.
    Returns (S, 15, 15) in the order psi, bg_gm, dp, dv, ba_gm.
    """
    lat = np.atleast_1d(np.asarray(lat, float))
    out = np.zeros((lat.size, 15, 15))
    ga = np.ascontiguousarray(gyro_gm_a, dtype=float)
    aa = np.ascontiguousarray(accel_gm_a, dtype=float)
    for k in range(lat.size):
        _nav_f(float(lat[k]), float(np.atleast_1d(h)[k]), np.ascontiguousarray(vel[k], float),
               np.ascontiguousarray(f_n[k], float), np.ascontiguousarray(c_bn[k], float),
               ga, aa, out[k])
    return out


@dataclass
class IntervalKinematics:
    """The nominal (mechanized) motion over one update interval of m samples.

    dt: (m,) sample durations, s; quat: (m + 1, 4) body-to-NED attitude at the interval start
    and at each sample end (the DCM at a sample's middle is the mean of its two ends);
    dtheta, dvel: (m, 3) corrected increments (rad, m/s) in body axes;
    lat, h: (m + 1,) and vel: (m + 1, 3): nominal navigation state at the same times.
    """

    dt: np.ndarray
    quat: np.ndarray
    dtheta: np.ndarray
    dvel: np.ndarray
    lat: np.ndarray
    h: np.ndarray
    vel: np.ndarray


@njit(cache=True)
def _dcm(q, out):  # pragma: no cover - compiled
    quat_dcm_into(q[0], q[1], q[2], q[3], out)


@njit(cache=True)
def _mm(a, b):  # pragma: no cover - compiled
    """Matrix product (numba's @ needs scipy's BLAS, which memscal does not depend on)."""
    n, k = a.shape
    m = b.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            aip = a[i, p]
            if aip != 0.0:
                for j in range(m):
                    out[i, j] += aip * b[p, j]
    return out


@njit(cache=True)
def _interval_kernel(dt, quat, dth, dvl, lat, h, vel, n_sub, ga, aa, ng2, na2, qgg,
                     qga):  # pragma: no cover - compiled
    m = dt.shape[0]
    a_tot = np.eye(15)
    b_tot = np.zeros((15, 24))
    qy = np.zeros((21, 21))
    c_int_t = np.zeros((3, 3))
    kth_t = np.zeros((3, 9))
    kdv_t = np.zeros((3, 9))
    dvn_t = np.zeros(3)
    c0 = np.empty((3, 3))
    c1 = np.empty((3, 3))
    cm = np.empty((3, 3))
    f = np.empty((15, 15))
    eye15 = np.eye(15)
    ay = np.eye(21)
    _dcm(quat[0], c0)
    k = 0
    for s in range(n_sub):
        k_end = (m * (s + 1)) // n_sub
        k_mid = (k + k_end) // 2
        dts = 0.0
        c_int = np.zeros((3, 3))
        kth = np.zeros((3, 9))
        kdv = np.zeros((3, 9))
        dvn = np.zeros(3)
        while k < k_end:
            _dcm(quat[k + 1], c1)
            d = dt[k]
            for a in range(3):
                for i in range(3):
                    cm[a, i] = 0.5 * (c0[a, i] + c1[a, i])
                    c_int[a, i] += cm[a, i] * d
            for a in range(3):
                for i in range(3):
                    for j in range(3):
                        kth[a, 3 * i + j] += cm[a, i] * dth[k, j]
                        kdv[a, 3 * i + j] += cm[a, i] * dvl[k, j]
                    dvn[a] += cm[a, i] * dvl[k, i]
            dts += d
            c0[:, :] = c1
            k += 1
        c_mean = c_int / dts
        f_n = dvn / dts
        _nav_f(lat[k_mid], h[k_mid], vel[k_mid], f_n, c_mean, ga, aa, f)
        fd = f * dts
        a_s = eye15 + fd + 0.5 * _mm(fd, fd)
        b_int = np.zeros((15, 24))
        b_int[0:3, 0:3] = c_int
        b_int[0:3, 3:12] = kth
        b_int[9:12, 12:15] = c_int
        b_int[9:12, 15:24] = kdv
        b_s = b_int + 0.5 * _mm(fd, b_int)
        qs = np.zeros((21, 21))
        for a in range(3):
            for b in range(3):
                acc_g = 0.0
                acc_a = 0.0
                for i in range(3):
                    acc_g += c_mean[a, i] * ng2[i] * c_mean[b, i]
                    acc_a += c_mean[a, i] * na2[i] * c_mean[b, i]
                qs[a, b] = acc_g
                qs[9 + a, 9 + b] = acc_a
                qs[a, 15 + b] = c_mean[a, b] * ng2[b]
                qs[15 + b, a] = c_mean[a, b] * ng2[b]
                qs[9 + a, 18 + b] = c_mean[a, b] * na2[b]
                qs[18 + b, 9 + a] = c_mean[a, b] * na2[b]
            qs[15 + a, 15 + a] = ng2[a]
            qs[18 + a, 18 + a] = na2[a]
            qs[3 + a, 3 + a] = qgg[a]
            qs[12 + a, 12 + a] = qga[a]
        qs *= dts
        ay[:15, :15] = a_s
        ayt = ay.T.copy()
        aq = _mm(_mm(ay, qs), ayt)
        qy = _mm(_mm(ay, qy), ayt) + 0.5 * (aq + qs)
        a_tot = _mm(a_s, a_tot)
        b_tot = _mm(a_s, b_tot) + b_s
        c_int_t += c_int
        kth_t += kth
        kdv_t += kdv
        dvn_t += dvn
    _dcm(quat[m], c1)
    return a_tot, b_tot, 0.5 * (qy + qy.T), c_int_t, kth_t, kdv_t, dvn_t, c1


def interval_transition(kin: IntervalKinematics, noise: SensorNoise, n_sub: int):
    """Discrete transition of the navigation part over one interval.

    Returns ``(A, B, Qy, sums)``: A (15, 15) maps the navigation errors from the interval
    start to its end, B (15, 24) maps the calibration states into them, Qy (21, 21) is the
    discrete process noise of ``[nav (15), nu_g (3), nu_a (3)]`` accumulated over the interval
    (so that it carries the correlation of the navigation errors with the integrated white
    noise), and ``sums`` holds the interval integrals used by the observations:
    ``c_int = sum C_k dt_k`` (3, 3), ``k_theta = sum kron(C_k, dtheta_k^T)`` (3, 9),
    ``k_vel`` likewise for dvel, ``dv_sf_n = sum C_k dvel_k`` (3,), ``c_end`` (3, 3) the DCM at
    the interval end.

    Per sub-step (``n_sub`` per interval, split by samples): ``Phi_s = I + F dt + F^2 dt^2/2``
    with F at the sub-step's middle sample (``nav_error_matrices``) and the sub-step mean
    DCM and specific force; ``B_s = B_int + F B_int dt / 2`` with the sample sums ``B_int``;
    ``Qy <- Ay Qy Ay^T + (Ay Qs Ay^T + Qs) / 2`` (trapezoidal), ``Qs = G Qc G^T dt`` with the
    white noise densities (ARW, VRW) and the GM intensities ``2 A sigma^2``.
    """
    m = kin.dt.size
    n_sub = max(1, min(int(n_sub), m))
    ng2 = np.ascontiguousarray(noise.gyro_arw, dtype=float) ** 2
    na2 = np.ascontiguousarray(noise.accel_vrw, dtype=float) ** 2
    ga = np.ascontiguousarray(noise.gyro_gm_a, dtype=float)
    aa = np.ascontiguousarray(noise.accel_gm_a, dtype=float)
    qgg = 2.0 * ga * np.asarray(noise.gyro_gm_sigma, float) ** 2
    qga = 2.0 * aa * np.asarray(noise.accel_gm_sigma, float) ** 2
    f8 = np.ascontiguousarray
    a, b, qy, c_int, kth, kdv, dvn, c_end = _interval_kernel(
        f8(kin.dt, dtype=float), f8(kin.quat, dtype=float), f8(kin.dtheta, dtype=float),
        f8(kin.dvel, dtype=float), f8(kin.lat, dtype=float), f8(kin.h, dtype=float),
        f8(kin.vel, dtype=float), n_sub, ga, aa, ng2, na2, qgg, qga)
    return a, b, qy, {"c_int": c_int, "k_theta": kth, "k_vel": kdv, "dv_sf_n": dvn,
                      "c_end": c_end}


def euler_error_to_ned(euler):
    """E (..., 3, 3): NED rotation error ``eps_n = E [droll, dpitch, dheading]`` of a
    body-to-NED attitude with Euler angles (roll, pitch, yaw) (..., 3), Z-Y-X sequence."""
    e = np.asarray(euler, float)
    p, y = e[..., 1], e[..., 2]
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    z = np.zeros_like(p)
    o = np.ones_like(p)
    return np.stack([np.stack([cy * cp, -sy, z], -1),
                     np.stack([sy * cp, cy, z], -1),
                     np.stack([-sp, z, o], -1)], axis=-2)


def fold_calibration(bias, matrix, d_bias, d_matrix):
    """Feedback of estimated residuals into the coefficients of the logged data.

    With the data corrected as ``w_c = (I + K)^-1 (w_meas - b)`` and residual errors
    ``w_c = (I + dK) w + db``, the coefficients of the logged data are
    ``K' = (I + K)(I + dK) - I`` and ``b' = b + (I + K) db`` (exact, no small-angle step).
    """
    ik = np.eye(3) + matrix
    return bias + ik @ d_bias, ik @ (np.eye(3) + d_matrix) - np.eye(3)


def calibration_jacobian(k_gyro, k_accel) -> np.ndarray:
    """d(coefficients)/d(residual states) at the current estimate, (24, 24), order CAL.

    From ``fold_calibration``: d b = (I + K) d(db) and vec(d K) = kron(I + K, I) vec(d dK)
    (row-major vec); maps the residual-state covariance to the coefficients' covariance.
    """
    j = np.zeros((24, 24))
    for off, k in ((0, k_gyro), (12, k_accel)):
        ik = np.eye(3) + k
        j[off:off + 3, off:off + 3] = ik
        j[off + 3:off + 12, off + 3:off + 12] = np.kron(ik, np.eye(3))
    return j
