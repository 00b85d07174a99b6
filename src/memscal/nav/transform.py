"""Frames and rotations: quaternions, direction cosine matrices, Euler angles, rotation
vectors, and geodetic/ECEF/NED conversions. Vectorized over leading array dimensions.

Conventions:
- Names of rotations read from-to, everywhere in memscal: ``c_bn`` / ``quat_bn`` take body
  vectors to NED (``v_n = c_bn v_b``), ``c_ne`` NED to ECEF, ``rot_be`` (a gtsam Rot3) body
  to ECEF; a suffix ``_ref`` marks the reference's body where the MEMS body is meant too.
- Quaternions are scalar first ``[w, x, y, z]``; ``quat_bn`` rotates body(FRD) vectors into
  NED: ``v_n = q * v_b * conj(q)`` and ``dcm_from_quat(q_bn) = C_bn`` with ``v_n = C_bn v_b``.
- Euler angles are roll, pitch, yaw (heading) in rad, the aerospace Z-Y-X sequence:
  ``C_bn = Rz(yaw) Ry(pitch) Rx(roll)`` with ``R*`` the active rotations about NED axes.
- A rotation vector ``phi`` is ``axis * angle``; ``quat_from_rotvec(phi)`` is the rotation of
  a frame by ``phi``, so that ``C_{b(k)}^{b(k-1)} = dcm_from_rotvec(phi)`` for a body that
  turned by ``phi`` (Savage, *Strapdown Analytics*, ch. 7).
- ECEF: WGS-84 Earth-centred Earth-fixed, m. ``dcm_ecef_to_ned(lat, lon) = C_e^n``.

Reference: Groves (2013) sections 2.2-2.4; Savage (2000) ch. 3 and 7.

Public names: skew, quat_mult, quat_conj, quat_normalize, quat_to_dcm, dcm_to_quat,
quat_from_rotvec, quat_to_rotvec, dcm_to_rotvec, dcm_from_rotvec, euler_to_dcm, dcm_to_euler,
euler_to_quat, quat_to_euler, quat_rotate, geodetic_to_ecef, ecef_to_geodetic,
dcm_ecef_to_ned, ned_offset_to_geodetic.
"""

from __future__ import annotations

import numpy as np

from memscal.nav import earth


def skew(v):
    """Cross-product matrix [v x], shape (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], axis=-1),
        np.stack([v[..., 2], z, -v[..., 0]], axis=-1),
        np.stack([-v[..., 1], v[..., 0], z], axis=-1)], axis=-2)


def quat_mult(p, q):
    """Hamilton product p * q of scalar-first quaternions (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_conj(q):
    """Conjugate (inverse of a unit quaternion)."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def quat_normalize(q):
    """Unit quaternion with non-negative scalar part."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_dcm(q):
    """DCM C with v_n = C v_b for q = quat_bn, shape (..., 3, 3)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], axis=-2)


def dcm_to_quat(c):
    """Unit quaternion (scalar >= 0) of a DCM, robust branch selection (Shepperd)."""
    c = np.asarray(c, dtype=float)
    shape = c.shape[:-2]
    c = c.reshape(-1, 3, 3)
    tr = np.trace(c, axis1=1, axis2=2)
    cand = np.stack([tr, c[:, 0, 0], c[:, 1, 1], c[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((c.shape[0], 4))
    for branch in range(4):
        i = k == branch
        if not np.any(i):
            continue
        m = c[i]
        if branch == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s,
                             (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s], 1)
        elif branch == 1:
            s = 2.0 * np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2])
            q[i] = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s,
                             (m[:, 0, 1] + m[:, 1, 0]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s], 1)
        elif branch == 2:
            s = 2.0 * np.sqrt(1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2])
            q[i] = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                             0.25 * s, (m[:, 1, 2] + m[:, 2, 1]) / s], 1)
        else:
            s = 2.0 * np.sqrt(1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2])
            q[i] = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                             (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], 1)
    return quat_normalize(q).reshape(*shape, 4)


def quat_from_rotvec(phi):
    """Quaternion of rotation vector phi (rad), exact for any angle, (..., 4)."""
    phi = np.asarray(phi, dtype=float)
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(x/2)/x with its series near zero
    small = angle < 1e-6
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), k * phi], axis=-1)


def quat_to_rotvec(q):
    """Rotation vector (rad) of a unit quaternion, angle in [0, pi]."""
    q = quat_normalize(q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-9
    k = np.where(small, 2.0 / np.maximum(q[..., :1], 1e-300), angle / np.where(small, 1.0, s))
    return k * q[..., 1:]


def dcm_to_rotvec(c):
    """Rotation vector (rad) of DCMs (..., 3, 3), batched SO(3) logarithm."""
    return quat_to_rotvec(dcm_to_quat(c))


def dcm_from_rotvec(phi):
    """DCM of rotation vector phi (Rodrigues), (..., 3, 3)."""
    return quat_to_dcm(quat_from_rotvec(phi))


def euler_to_dcm(roll, pitch, yaw):
    """C_bn from roll, pitch, yaw (rad), Z-Y-X sequence, (..., 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], axis=-2)


def dcm_to_euler(c):
    """Roll, pitch, yaw (rad) of C_bn; yaw in (-pi, pi]. Returns array (..., 3)."""
    c = np.asarray(c, dtype=float)
    roll = np.arctan2(c[..., 2, 1], c[..., 2, 2])
    pitch = np.arcsin(np.clip(-c[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(c[..., 1, 0], c[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(roll, pitch, yaw):
    """quat_bn from roll, pitch, yaw (rad)."""
    hr, hp, hy = 0.5 * np.asarray(roll), 0.5 * np.asarray(pitch), 0.5 * np.asarray(yaw)
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    q = np.stack([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
                  cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr], axis=-1)
    return quat_normalize(q)


def quat_to_euler(q):
    """Roll, pitch, yaw (rad) of quat_bn, (..., 3)."""
    return dcm_to_euler(quat_to_dcm(q))


def quat_rotate(q, v):
    """Rotate vectors v (..., 3) by quaternions q (..., 4): q * v * conj(q)."""
    return np.einsum("...ij,...j->...i", quat_to_dcm(q), np.asarray(v, dtype=float))


def geodetic_to_ecef(lat_rad, lon_rad, height_m):
    """WGS-84 geodetic to ECEF, m, (..., 3)."""
    _, n = earth.principal_radii(lat_rad)
    cl = np.cos(lat_rad)
    return np.stack([(n + height_m) * cl * np.cos(lon_rad),
                     (n + height_m) * cl * np.sin(lon_rad),
                     (n * (1.0 - earth.E2) + height_m) * np.sin(lat_rad)], axis=-1)


def ecef_to_geodetic(r_ecef):
    """ECEF (m) to WGS-84 latitude, longitude (rad) and height (m); Bowring's start and
    Newton refinement, accurate to < 1e-9 m for terrestrial points. Returns (lat, lon, h)."""
    r = np.asarray(r_ecef, dtype=float)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - earth.E2))
    for _ in range(6):
        _, n = earth.principal_radii(lat)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - earth.E2 * n / (n + h)))
    _, n = earth.principal_radii(lat)
    h = p / np.cos(lat) - n
    return lat, lon, h


def dcm_ecef_to_ned(lat_rad, lon_rad):
    """C_e^n: rotates ECEF-resolved vectors into the local NED frame, (..., 3, 3)."""
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    so, co = np.sin(lon_rad), np.cos(lon_rad)
    zero = np.zeros_like(sl)
    return np.stack([
        np.stack([-sl * co, -sl * so, cl], -1),
        np.stack([-so, co, zero], -1),
        np.stack([-cl * co, -cl * so, -sl], -1)], axis=-2)


def ned_offset_to_geodetic(lat_rad, lon_rad, height_m, offset_ned_m):
    """Small NED offset (m) added to a geodetic position, first order in offset/R."""
    m, n = earth.principal_radii(lat_rad)
    d = np.asarray(offset_ned_m, dtype=float)
    return (lat_rad + d[..., 0] / (m + height_m),
            lon_rad + d[..., 1] / ((n + height_m) * np.cos(lat_rad)),
            height_m - d[..., 2])
