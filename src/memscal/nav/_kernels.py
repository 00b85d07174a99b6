"""Compiled hot loops (numba): strapdown integration of increments and first-order
Gauss-Markov sequences. Kept small and scalar; the public wrappers live in ``strapdown`` and
``error_model``. Constants are passed in from ``memscal.nav.earth`` so there is one source.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from memscal.nav import earth

_A = earth.A
_E2 = earth.E2
_F = earth.F
_RATE = earth.RATE
_GE = earth.GE
_K = earth.K_SOMIGLIANA
_MR = earth.M_RATIO


@njit(cache=True, fastmath=False)
def _gravity(lat, h):
    s2 = math.sin(lat) ** 2
    g0 = _GE * (1.0 + _K * s2) / math.sqrt(1.0 - _E2 * s2)
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _MR - 2.0 * _F * s2) * h + 3.0 * h * h / (_A * _A))


@njit(cache=True)
def _radii(lat):
    s2 = math.sin(lat) ** 2
    x = 1.0 - _E2 * s2
    n = _A / math.sqrt(x)
    return n * (1.0 - _E2) / x, n


@njit(cache=True)
def _qmul(p, q, out):
    w = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    x = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    y = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    z = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    out[0] = w
    out[1] = x
    out[2] = y
    out[3] = z


@njit(cache=True)
def quat_dcm_into(w, x, y, z, out):  # pragma: no cover - compiled
    """The DCM (3, 3) of the unit quaternion (w, x, y, z), written into ``out``."""
    out[0, 0] = w * w + x * x - y * y - z * z
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = w * w - x * x + y * y - z * z
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = w * w - x * x - y * y + z * z


@njit(cache=True)
def _qrotvec(phi0, phi1, phi2, out):
    a2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    a = math.sqrt(a2)
    if a < 1e-6:
        c = 1.0 - a2 / 8.0
        k = 0.5 - a2 / 48.0
    else:
        c = math.cos(0.5 * a)
        k = math.sin(0.5 * a) / a
    out[0] = c
    out[1] = k * phi0
    out[2] = k * phi1
    out[3] = k * phi2


@njit(cache=True)
def _rotate(q, v0, v1, v2, out):
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = (w * w + x * x - y * y - z * z) * v0 + 2 * (x * y - w * z) * v1 + 2 * (x * z + w * y) * v2
    out[1] = 2 * (x * y + w * z) * v0 + (w * w - x * x + y * y - z * z) * v1 + 2 * (y * z - w * x) * v2
    out[2] = 2 * (x * z - w * y) * v0 + 2 * (y * z + w * x) * v1 + (w * w - x * x - y * y + z * z) * v2


@njit(cache=True)
def strapdown_ned(t, dth, dv, lat0, lon0, h0, v0, q0, dth_prev, dv_prev, aid_h, aid_vd,
                  use_aid):  # pragma: no cover - compiled
    """Integrate increments k = 1..N-1 from the state at t[0]; see strapdown.integrate."""
    n = t.shape[0]
    lat = np.empty(n)
    lon = np.empty(n)
    hgt = np.empty(n)
    vel = np.empty((n, 3))
    quat = np.empty((n, 4))
    lat[0] = lat0
    lon[0] = lon0
    hgt[0] = h0
    vel[0, :] = v0
    quat[0, :] = q0
    qb = np.empty(4)
    qn = np.empty(4)
    tmp = np.empty(4)
    fn = np.empty(3)
    pth0, pth1, pth2 = dth_prev[0], dth_prev[1], dth_prev[2]
    pdv0, pdv1, pdv2 = dv_prev[0], dv_prev[1], dv_prev[2]
    # previous-step changes for extrapolation of the mid-interval nav state
    dlat_p = 0.0
    dh_p = 0.0
    dvn_p = 0.0
    dve_p = 0.0
    dvd_p = 0.0
    have_prev = False
    for k in range(1, n):
        dt = t[k] - t[k - 1]
        a0, a1, a2 = dth[k, 0], dth[k, 1], dth[k, 2]
        b0, b1, b2 = dv[k, 0], dv[k, 1], dv[k, 2]
        # body rotation vector with coning correction (previous-sample algorithm)
        phi0 = a0 + (pth1 * a2 - pth2 * a1) / 12.0
        phi1 = a1 + (pth2 * a0 - pth0 * a2) / 12.0
        phi2 = a2 + (pth0 * a1 - pth1 * a0) / 12.0
        # velocity increment with rotation and sculling compensation, body axes at t[k-1]
        s0 = b0 + 0.5 * (a1 * b2 - a2 * b1) + ((pth1 * b2 - pth2 * b1) + (pdv1 * a2 - pdv2 * a1)) / 12.0
        s1 = b1 + 0.5 * (a2 * b0 - a0 * b2) + ((pth2 * b0 - pth0 * b2) + (pdv2 * a0 - pdv0 * a2)) / 12.0
        s2 = b2 + 0.5 * (a0 * b1 - a1 * b0) + ((pth0 * b1 - pth1 * b0) + (pdv0 * a1 - pdv1 * a0)) / 12.0
        # mid-interval navigation state, extrapolated from the previous step
        if have_prev:
            lat_m = lat[k - 1] + 0.5 * dlat_p
            h_m = hgt[k - 1] + 0.5 * dh_p
            vn_m = vel[k - 1, 0] + 0.5 * dvn_p
            ve_m = vel[k - 1, 1] + 0.5 * dve_p
            vd_m = vel[k - 1, 2] + 0.5 * dvd_p
        else:
            lat_m = lat[k - 1]
            h_m = hgt[k - 1]
            vn_m = vel[k - 1, 0]
            ve_m = vel[k - 1, 1]
            vd_m = vel[k - 1, 2]
        rm, rn = _radii(lat_m)
        sl = math.sin(lat_m)
        cl = math.cos(lat_m)
        wie0 = _RATE * cl
        wie2 = -_RATE * sl
        wen0 = ve_m / (rn + h_m)
        wen1 = -vn_m / (rm + h_m)
        wen2 = -ve_m * sl / cl / (rn + h_m)
        win0 = wie0 + wen0
        win1 = wen1
        win2 = wie2 + wen2
        z0, z1, z2 = win0 * dt, win1 * dt, win2 * dt
        # specific-force velocity change resolved in nav, with half the nav-frame rotation
        _rotate(quat[k - 1], s0, s1, s2, fn)
        f0 = fn[0] - 0.5 * (z1 * fn[2] - z2 * fn[1])
        f1 = fn[1] - 0.5 * (z2 * fn[0] - z0 * fn[2])
        f2 = fn[2] - 0.5 * (z0 * fn[1] - z1 * fn[0])
        # gravity and Coriolis at mid-interval: g - (2 w_ie + w_en) x v
        c0 = 2.0 * wie0 + wen0
        c1 = wen1
        c2 = 2.0 * wie2 + wen2
        g = _gravity(lat_m, h_m)
        vn = vel[k - 1, 0] + f0 - (c1 * vd_m - c2 * ve_m) * dt
        ve = vel[k - 1, 1] + f1 - (c2 * vn_m - c0 * vd_m) * dt
        vd = vel[k - 1, 2] + f2 + (g - (c0 * ve_m - c1 * vn_m)) * dt
        if use_aid:
            vd = aid_vd[k]
        # attitude: q(k) = q(-zeta) * q(k-1) * q(phi)
        _qrotvec(phi0, phi1, phi2, qb)
        _qmul(quat[k - 1], qb, tmp)
        _qrotvec(-z0, -z1, -z2, qn)
        _qmul(qn, tmp, qb)
        norm = math.sqrt(qb[0] ** 2 + qb[1] ** 2 + qb[2] ** 2 + qb[3] ** 2)
        for i in range(4):
            quat[k, i] = qb[i] / norm
        # position: trapezoidal velocity, radii at mid-interval
        if use_aid:
            hgt[k] = aid_h[k]
        else:
            hgt[k] = hgt[k - 1] - 0.5 * (vel[k - 1, 2] + vd) * dt
        h_mid = 0.5 * (hgt[k - 1] + hgt[k])
        lat[k] = lat[k - 1] + 0.5 * (vel[k - 1, 0] + vn) * dt / (rm + h_mid)
        lat_mid = 0.5 * (lat[k - 1] + lat[k])
        _, rn2 = _radii(lat_mid)
        lon[k] = lon[k - 1] + 0.5 * (vel[k - 1, 1] + ve) * dt / ((rn2 + h_mid) * math.cos(lat_mid))
        dlat_p = lat[k] - lat[k - 1]
        dh_p = hgt[k] - hgt[k - 1]
        dvn_p = vn - vel[k - 1, 0]
        dve_p = ve - vel[k - 1, 1]
        dvd_p = vd - vel[k - 1, 2]
        have_prev = True
        vel[k, 0] = vn
        vel[k, 1] = ve
        vel[k, 2] = vd
        pth0, pth1, pth2 = a0, a1, a2
        pdv0, pdv1, pdv2 = b0, b1, b2
    return lat, lon, hgt, vel, quat


@njit(cache=True)
def gauss_markov_sequence(phi, q_std, x0, w):  # pragma: no cover - compiled
    """x[k] = phi * x[k-1] + q_std * w[k] per column; x[0] = x0 + ... ; w (N, m) unit normal."""
    n, m = w.shape
    x = np.empty((n, m))
    for j in range(m):
        prev = x0[j]
        for k in range(n):
            prev = phi[j] * prev + q_std[j] * w[k, j]
            x[k, j] = prev
    return x


@njit(cache=True)
def body_frame_integrals(dth, dv):  # pragma: no cover - compiled
    """Attitude of body(k) relative to body(0) by chaining the rotation vectors dth (N, 3)
    (q[0] identity; no coning term: a starting point, not a navigation), and the running
    sum of the velocity increments dv (N, 3) resolved in body(0) axes."""
    n = dth.shape[0]
    q = np.empty((n, 4))
    f0 = np.empty((n, 3))
    q[0, 0], q[0, 1], q[0, 2], q[0, 3] = 1.0, 0.0, 0.0, 0.0
    dq = np.empty(4)
    r = np.empty(3)
    f0[0, 0], f0[0, 1], f0[0, 2] = dv[0, 0], dv[0, 1], dv[0, 2]
    for k in range(1, n):
        _qrotvec(dth[k, 0], dth[k, 1], dth[k, 2], dq)
        _qmul(q[k - 1], dq, q[k])
        s = math.sqrt(q[k, 0] ** 2 + q[k, 1] ** 2 + q[k, 2] ** 2 + q[k, 3] ** 2)
        for i in range(4):
            q[k, i] /= s
        _rotate(q[k], dv[k, 0], dv[k, 1], dv[k, 2], r)
        for i in range(3):
            f0[k, i] = f0[k - 1, i] + r[i]
    return q, f0
