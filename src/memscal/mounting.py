"""The mounting of the MEMS case on the reference body, and its split from the triads'
non-orthogonality (docs/coefficients.md, "Mounting").

Frames: ``c_mount`` is the rotation MEMS case -> reference body (a vector in MEMS axes
``x_m`` is ``c_mount @ x_m`` in body axes), given as roll, pitch, yaw (rad, the order of
memscal.nav.transform.euler_to_dcm). A calibration in which the mounting is declared models

    w_meas = (I + Kg) c_mount^T w_body + bg + ...     f_meas = (I + Ka) c_mount^T f_body + ...

so a mounting error R (true mounting ``c_mount R``) appears in both matrices as
``(I + K) R^T``: to first order the same antisymmetric part ``-[delta x]`` in Kg and Ka. The
split puts the rotation that both triads share into the mounting and leaves each triad's
own deviation in its matrix:

    the mounting is the rotation that makes asym(Kg) + asym(Ka) = 0, asym(K) = (K - K^T) / 2

(exactly: ``I + K' = (I + K_eff) R`` with R found by Newton steps). What remains
antisymmetric in Kg and Ka is the gyro triad's rotation against the accelerometer triad's
(half of it each, opposite signs), the symmetric parts their non-orthogonality and scale.

Public names: MOUNT_PRIOR_SIGMA_RAD, skew, exp_rotation, dcm, rotation_columns,
split_direction, split,
split_linear, express, rotation_error.
"""

from __future__ import annotations

import numpy as np

from memscal.nav import transform

#: Prior sigma (rad, each axis) of the mounting's residual rotation about the coarse
#: estimate (memscal.graph.coarse.coarse_mounting: a few tenths of a degree on a drive).
MOUNT_PRIOR_SIGMA_RAD = np.deg2rad(2.0)

# The calibration vector's layout (memscal.graph.factors.CAL_NAMES): bg(3) ba(3) Kg(9) Ka(9).
_KG, _KA = slice(6, 15), slice(15, 24)


def skew(v) -> np.ndarray:
    """[v x] (3, 3)."""
    x, y, z = np.asarray(v, float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _vee_asym(k: np.ndarray) -> np.ndarray:
    """a with asym(k) = [a x]."""
    a = 0.5 * (k - k.T)
    return np.array([a[2, 1], a[0, 2], a[1, 0]])


def exp_rotation(v) -> np.ndarray:
    """exp([v x]) (3, 3), v a rotation vector, rad."""
    v = np.asarray(v, float)
    ang = float(np.linalg.norm(v))
    s = skew(v)
    if ang < 1e-12:
        return np.eye(3) + s
    return np.eye(3) + np.sin(ang) / ang * s + (1 - np.cos(ang)) / ang**2 * s @ s


def rotation_columns() -> np.ndarray:
    """J (24, 3): the change of the calibration vector (bg, ba, Kg, Ka) that a small mounting
    rotation delta (rad, MEMS axes) makes, d(Kg) = d(Ka) = -[delta x]."""
    j = np.zeros((24, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1.0
        j[_KG, i] = j[_KA, i] = -skew(e).ravel()
    return j


def split_direction() -> np.ndarray:
    """T (3, 24): delta = T c, the first-order mounting rotation of a calibration vector,
    -(vee(asym Kg) + vee(asym Ka)) / 2; T @ rotation_columns() = I."""
    t = np.zeros((3, 24))
    for blk in (_KG, _KA):
        for r in range(3):
            for c in range(3):
                e = np.zeros((3, 3))
                e[r, c] = 1.0
                t[:, blk.start + 3 * r + c] = -0.5 * _vee_asym(e)
    return t


def split(kg: np.ndarray, ka: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, Kg', Ka'): the shared rotation R (3, 3) and the matrices without it,
    I + K' = (I + K) R, with asym(Kg') + asym(Ka') = 0 (to 1e-15)."""
    r = np.eye(3)
    eye = np.eye(3)
    for _ in range(20):
        g, a = (eye + kg) @ r - eye, (eye + ka) @ r - eye
        d = -0.5 * (_vee_asym(g) + _vee_asym(a))
        if np.max(np.abs(d)) < 1e-15:
            break
        r = r @ exp_rotation(d)
    return r, (eye + kg) @ r - eye, (eye + ka) @ r - eye


def split_linear() -> np.ndarray:
    """L (27, 24): (c', delta) = L c to first order, for covariances: c' = (I - J T) c."""
    j, t = rotation_columns(), split_direction()
    return np.vstack([np.eye(24) - j @ t, t])


def express(matrix: np.ndarray, c_from: np.ndarray, c_to: np.ndarray) -> np.ndarray:
    """A triad's matrix relative to mounting c_from, re-expressed relative to c_to (both MEMS
    -> body): I + K_to = (I + K_from) c_from^T c_to (exact)."""
    eye = np.eye(3)
    return (eye + matrix) @ np.asarray(c_from).T @ np.asarray(c_to) - eye


def rotation_error(c_est: np.ndarray, c_true: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, MEMS axes) of c_est^T c_true: the true mounting's rotation
    from the estimate, the quantity whose sigma a calibration reports."""
    import gtsam

    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(np.asarray(c_est).T @ c_true)))


def dcm(rpy_rad) -> np.ndarray:
    """c_mount (MEMS -> body) from roll, pitch, yaw (rad)."""
    return transform.euler_to_dcm(*np.asarray(rpy_rad, float))
