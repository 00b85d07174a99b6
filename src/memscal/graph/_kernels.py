"""Compiled loop (numba): exact preintegrated deltas of each keyframe interval.

For interval i (samples idx[i]+1 .. idx[i+1]) the body rotation relative to the interval's
first body frame, the velocity and position changes (no gravity) are accumulated sample by
sample with the same coning and sculling terms as the strapdown mechanization, from
increments from which Earth rotation and Coriolis have already been removed (so that the
ECEF frame acts as non-rotating for gtsam's preintegration). Outputs are the rotation
vector of Delta R, Delta v and Delta p in the first body frame, as gtsam defines them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from memscal.nav._kernels import quat_dcm_into


@njit(cache=True)
def _qmul(p0, p1, p2, p3, q0, q1, q2, q3):
    return (p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
            p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0)


@njit(cache=True)
def interval_subdeltas(dth, dv, dt, idx, n_sub):  # pragma: no cover - compiled
    """dth, dv (N, 3) increments; dt (N,) sample lengths; idx (K+1,) keyframe sample
    indices (interval i covers samples idx[i]+1 .. idx[i+1]). At the ends of ``n_sub``
    sub-blocks of each interval (split by sample count): theta (K, n_sub, 3) rotation vector
    of the body rotation since the interval's start, v, p (K, n_sub, 3) velocity and
    position change in the interval's first body frame (no gravity), and the sub-block
    lengths dts (K, n_sub)."""
    k_int = idx.shape[0] - 1
    theta = np.zeros((k_int, n_sub, 3))
    vel = np.zeros((k_int, n_sub, 3))
    pos = np.zeros((k_int, n_sub, 3))
    dts = np.zeros((k_int, n_sub))
    for i in range(k_int):
        q0, q1, q2, q3 = 1.0, 0.0, 0.0, 0.0
        v0 = v1 = v2 = 0.0
        p0 = p1 = p2 = 0.0
        n_s = idx[i + 1] - idx[i]
        blk = 0
        t_blk = 0.0
        for kk in range(n_s):
            k = idx[i] + 1 + kk
            a0, a1, a2 = dth[k, 0], dth[k, 1], dth[k, 2]
            b0, b1, b2 = dv[k, 0], dv[k, 1], dv[k, 2]
            c0, c1, c2 = dth[k - 1, 0], dth[k - 1, 1], dth[k - 1, 2]
            e0, e1, e2 = dv[k - 1, 0], dv[k - 1, 1], dv[k - 1, 2]
            s0 = b0 + 0.5 * (a1 * b2 - a2 * b1) + ((c1 * b2 - c2 * b1) + (e1 * a2 - e2 * a1)) / 12.0
            s1 = b1 + 0.5 * (a2 * b0 - a0 * b2) + ((c2 * b0 - c0 * b2) + (e2 * a0 - e0 * a2)) / 12.0
            s2 = b2 + 0.5 * (a0 * b1 - a1 * b0) + ((c0 * b1 - c1 * b0) + (e0 * a1 - e1 * a0)) / 12.0
            w, x, y, z = q0, q1, q2, q3
            r0 = (w * w + x * x - y * y - z * z) * s0 + 2 * (x * y - w * z) * s1 + 2 * (x * z + w * y) * s2
            r1 = 2 * (x * y + w * z) * s0 + (w * w - x * x + y * y - z * z) * s1 + 2 * (y * z - w * x) * s2
            r2 = 2 * (x * z - w * y) * s0 + 2 * (y * z + w * x) * s1 + (w * w - x * x - y * y + z * z) * s2
            h = dt[k]
            p0 += (v0 + 0.5 * r0) * h
            p1 += (v1 + 0.5 * r1) * h
            p2 += (v2 + 0.5 * r2) * h
            v0 += r0
            v1 += r1
            v2 += r2
            t_blk += h
            f0 = a0 + (c1 * a2 - c2 * a1) / 12.0
            f1 = a1 + (c2 * a0 - c0 * a2) / 12.0
            f2 = a2 + (c0 * a1 - c1 * a0) / 12.0
            ang = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            if ang < 1e-8:
                cw = 1.0 - ang * ang / 8.0
                sk = 0.5 - ang * ang / 48.0
            else:
                cw = math.cos(0.5 * ang)
                sk = math.sin(0.5 * ang) / ang
            q0, q1, q2, q3 = _qmul(q0, q1, q2, q3, cw, sk * f0, sk * f1, sk * f2)
            nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
            q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
            # end of a sub-block: record the state
            if (kk + 1) * n_sub >= (blk + 1) * n_s:
                qq0, qq1, qq2, qq3 = q0, q1, q2, q3
                if qq0 < 0.0:
                    qq0, qq1, qq2, qq3 = -qq0, -qq1, -qq2, -qq3
                sn = math.sqrt(qq1 * qq1 + qq2 * qq2 + qq3 * qq3)
                kq = 2.0 if sn < 1e-12 else 2.0 * math.atan2(sn, qq0) / sn
                theta[i, blk, 0] = kq * qq1
                theta[i, blk, 1] = kq * qq2
                theta[i, blk, 2] = kq * qq3
                vel[i, blk, 0] = v0
                vel[i, blk, 1] = v1
                vel[i, blk, 2] = v2
                pos[i, blk, 0] = p0
                pos[i, blk, 1] = p1
                pos[i, blk, 2] = p2
                dts[i, blk] = t_blk
                t_blk = 0.0
                blk += 1
    return theta, vel, pos, dts


@njit(cache=True)
def matrix_error_sensitivities(dth, dv, dt, idx, t_a, t_g):  # pragma: no cover - compiled
    """First-order effect on each interval's preintegrated rotation and velocity deltas
    (interval i: samples idx[i]+1 .. idx[i+1]) of a constant bias and of a matrix error,
    sample by sample: the data's error is e_s = T dK x_s per sample (x_s the rate or
    specific force, T = t_g or t_a = (I + K^)^-1, dK row-major as vec (9)).

    Returns per interval G = sum R_s dt (velocity per accelerometer bias), W (3, 9) the
    velocity per vec(dK_a), Vb (3, 3) the velocity per gyro bias through the attitude it
    builds up (-sum R_s [dv_s x] phi_s), VK (3, 9) the same per vec(dK_g), Tb (3, 3) and
    TK (3, 9) the rotation (end frame) per gyro bias and per vec(dK_g). R_s: the body
    rotation at the middle of sample s relative to the interval's first frame (first order
    in dth); phi_s the attitude error built up until then, in the sample's frame."""
    k_int = idx.shape[0] - 1
    g = np.zeros((k_int, 3, 3))
    w = np.zeros((k_int, 3, 9))
    vb = np.zeros((k_int, 3, 3))
    vk = np.zeros((k_int, 3, 9))
    tb = np.zeros((k_int, 3, 3))
    tk = np.zeros((k_int, 3, 9))
    r = np.empty((3, 3))
    step = np.empty((3, 3))
    pb = np.empty((3, 3))
    pk = np.empty((3, 9))
    ek = np.empty((3, 9))
    cb = np.empty((3, 3))
    ck = np.empty((3, 9))
    nb = np.empty((3, 3))
    nk = np.empty((3, 9))
    for i in range(k_int):
        q0, q1, q2, q3 = 1.0, 0.0, 0.0, 0.0
        pb[:, :] = 0.0
        pk[:, :] = 0.0
        for k in range(idx[i] + 1, idx[i + 1] + 1):
            a0, a1, a2 = dth[k, 0], dth[k, 1], dth[k, 2]
            m0, m1, m2, m3 = _qmul(q0, q1, q2, q3, 1.0, 0.25 * a0, 0.25 * a1, 0.25 * a2)
            nm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3)
            quat_dcm_into(m0 / nm, m1 / nm, m2 / nm, m3 / nm, r)
            h = dt[k]
            x0, x1, x2 = dv[k, 0], dv[k, 1], dv[k, 2]
            for a in range(3):
                for b in range(3):
                    for c in range(3):
                        ek[a, 3 * b + c] = t_g[a, b] * dth[k, c]
            # the attitude errors at the sample's middle (half its own), -[dv x] of them
            for col in range(3):
                p0 = pb[0, col] + (0.5 * h if col == 0 else 0.0)
                p1 = pb[1, col] + (0.5 * h if col == 1 else 0.0)
                p2 = pb[2, col] + (0.5 * h if col == 2 else 0.0)
                cb[0, col] = -(x1 * p2 - x2 * p1)
                cb[1, col] = -(x2 * p0 - x0 * p2)
                cb[2, col] = -(x0 * p1 - x1 * p0)
            for col in range(9):
                p0 = pk[0, col] + 0.5 * ek[0, col]
                p1 = pk[1, col] + 0.5 * ek[1, col]
                p2 = pk[2, col] + 0.5 * ek[2, col]
                ck[0, col] = -(x1 * p2 - x2 * p1)
                ck[1, col] = -(x2 * p0 - x0 * p2)
                ck[2, col] = -(x0 * p1 - x1 * p0)
            for a in range(3):
                for b in range(3):
                    rab = r[a, b]
                    g[i, a, b] += rab * h
                    for c in range(3):
                        vb[i, a, c] += rab * cb[b, c]
                        tac = rab * t_a[b, c]
                        for e in range(3):
                            w[i, a, 3 * c + e] += tac * dv[k, e]
                    for c in range(9):
                        vk[i, a, c] += rab * ck[b, c]
            # errors built up to the sample's end, carried into the next sample's frame
            q0, q1, q2, q3 = _qmul(q0, q1, q2, q3, 1.0, 0.5 * a0, 0.5 * a1, 0.5 * a2)
            nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
            q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
            ns = math.sqrt(1.0 + 0.25 * (a0 * a0 + a1 * a1 + a2 * a2))
            quat_dcm_into(1.0 / ns, 0.5 * a0 / ns, 0.5 * a1 / ns, 0.5 * a2 / ns, step)
            for a in range(3):
                for col in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += step[b, a] * (pb[b, col] + (h if b == col else 0.0))
                    nb[a, col] = acc
                for col in range(9):
                    acc = 0.0
                    for b in range(3):
                        acc += step[b, a] * (pk[b, col] + ek[b, col])
                    nk[a, col] = acc
            pb[:, :] = nb
            pk[:, :] = nk
        tb[i] = pb
        tk[i] = pk
    return g, w, vb, vk, tb, tk


@njit(cache=True)
def earth_terms_body(t_ref, quat_bn, lat_rad, vel_ned, c_mount, eps_n, rate,
                     t_out):  # pragma: no cover - compiled
    """Earth rate w_ie and Coriolis 2 w_ie x v (NED at the reference samples, turned by the
    attitude error eps_n (N, 3) as v + eps x v) in MEMS body axes C_mount^T C_bn^T, then
    linearly interpolated to the sorted times t_out (held constant outside t_ref, as
    np.interp). rate: the Earth's rotation rate, rad/s. Returns we_b, ac_b (M, 3)."""
    n = t_ref.shape[0]
    we_ref = np.empty((n, 3))
    ac_ref = np.empty((n, 3))
    c = np.empty((3, 3))
    for i in range(n):
        w0, w1, w2 = rate * math.cos(lat_rad[i]), 0.0, -rate * math.sin(lat_rad[i])
        v0, v1, v2 = vel_ned[i, 0], vel_ned[i, 1], vel_ned[i, 2]
        a0 = 2.0 * (w1 * v2 - w2 * v1)
        a1 = 2.0 * (w2 * v0 - w0 * v2)
        a2 = 2.0 * (w0 * v1 - w1 * v0)
        e0, e1, e2 = eps_n[i, 0], eps_n[i, 1], eps_n[i, 2]
        w0, w1, w2 = (w0 + e1 * w2 - e2 * w1, w1 + e2 * w0 - e0 * w2,
                      w2 + e0 * w1 - e1 * w0)
        a0, a1, a2 = (a0 + e1 * a2 - e2 * a1, a1 + e2 * a0 - e0 * a2,
                      a2 + e0 * a1 - e1 * a0)
        quat_dcm_into(quat_bn[i, 0], quat_bn[i, 1], quat_bn[i, 2], quat_bn[i, 3], c)
        # reference body axes: C_bn^T x
        bw0 = c[0, 0] * w0 + c[1, 0] * w1 + c[2, 0] * w2
        bw1 = c[0, 1] * w0 + c[1, 1] * w1 + c[2, 1] * w2
        bw2 = c[0, 2] * w0 + c[1, 2] * w1 + c[2, 2] * w2
        ba0 = c[0, 0] * a0 + c[1, 0] * a1 + c[2, 0] * a2
        ba1 = c[0, 1] * a0 + c[1, 1] * a1 + c[2, 1] * a2
        ba2 = c[0, 2] * a0 + c[1, 2] * a1 + c[2, 2] * a2
        for j in range(3):
            we_ref[i, j] = c_mount[0, j] * bw0 + c_mount[1, j] * bw1 + c_mount[2, j] * bw2
            ac_ref[i, j] = c_mount[0, j] * ba0 + c_mount[1, j] * ba1 + c_mount[2, j] * ba2
    m = t_out.shape[0]
    we_b = np.empty((m, 3))
    ac_b = np.empty((m, 3))
    pos = np.searchsorted(t_ref, t_out, side="right")
    for i in range(m):
        k = pos[i]
        if k <= 0 or n == 1:
            lo, hi, f = 0, 0, 0.0
        elif k >= n:
            lo, hi, f = n - 1, n - 1, 0.0
        else:
            lo, hi = k - 1, k
            f = (t_out[i] - t_ref[lo]) / (t_ref[hi] - t_ref[lo])
        for j in range(3):
            we_b[i, j] = we_ref[lo, j] + f * (we_ref[hi, j] - we_ref[lo, j])
            ac_b[i, j] = ac_ref[lo, j] + f * (ac_ref[hi, j] - ac_ref[lo, j])
    return we_b, ac_b
