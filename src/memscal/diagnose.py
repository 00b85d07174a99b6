"""Likely causes of a bad fit, from the data and the residuals: the reasons a ``fail`` or
``warn`` verdict (memscal.quality) names.

- **Axis mapping / mounting** (``axis_mapping``): the linear map M that best takes the
  reference's rotation over each 1-s interval (in MEMS axes by the declared mounting) to the
  MEMS's own (least squares over intervals that turn). M ~ I where the declared mounting and
  the MEMS axes agree (within the scale factors and misalignments a calibration estimates);
  swapped or sign-flipped axes give a permutation with det -1, an undeclared mounting a
  rotation.
- **Lever arm** (``lever_arm_error``): each keyframe interval's velocity change by the MEMS
  against the reference's moved to the sensor by the declared arm; a declared arm wrong by
  dl leaves ``Delta[R (omega x dl)]`` (0.5 m and a turn starting at 0.3 rad/s: 0.15 m/s in
  one second, fifty times the reference's velocity error change). The estimator's own
  residuals do not show it: its velocity states follow the reference's tight differenced
  factors and the IMU factors absorb the rest.
- **Prior conflict** (``prior_conflicts``): coefficients that sit several prior sigmas from
  the prior mean (a wrong factory file, a unit worse than its data sheet).

Thresholds are the module's constants. Public names: AXIS_TOLERANCE, AXIS_SIGNIFICANCE,
LEVER_ARM_MIN_M,
PRIOR_CONFLICT_SIGMA, axis_mapping, lever_arm_error, prior_conflicts, describe_map.
"""

from __future__ import annotations

import numpy as np

#: Largest deviation of the fitted axis map from identity that a calibration absorbs
#: (scale factors and misalignments of a few per cent at most).
AXIS_TOLERANCE = 0.05
#: Smallest lever-arm error reported, m, and its significance in sigmas of the fit.
LEVER_ARM_MIN_M = 0.05
LEVER_ARM_SIGMA = 5.0
#: Keyframe intervals used by the lever-arm fit change their body rate by at least this
#: much, rad/s (the others carry no omega x l pattern).
LEVER_ARM_MIN_TURN_RAD_S = 0.005
#: Coefficients further than this many prior sigmas from the prior mean are named.
PRIOR_CONFLICT_SIGMA = 5.0
#: A deviation of the axis map from identity counts where it exceeds this many of its
#: standard errors (a car's roll and pitch rotations determine M's x, y columns poorly).
AXIS_SIGNIFICANCE = 5.0
#: Intervals used by the axis fit turn by at least this much, rad.
MIN_TURN_RAD = 0.02


def axis_mapping(theta_mems: np.ndarray, theta_ref: np.ndarray) -> dict | None:
    """The 3x3 map M with theta_mems ~ M theta_ref + b (rows: per-interval rotation vectors,
    rad, both in MEMS axes by the declared mounting; b the bias's share) over the intervals
    that turn; None with too few of them. ``max_deviation_from_identity`` counts only the
    elements the drive determines (beyond AXIS_SIGNIFICANCE standard errors)."""
    sel = np.linalg.norm(theta_ref, axis=1) > MIN_TURN_RAD
    if sel.sum() < 20:
        return None
    # with a constant (the gyro bias times the interval): on a car the roll and pitch
    # rotations are ~1e-3 rad, and a 20 deg/h bias alone would put 0.1 into M's x, y columns
    a = np.hstack([theta_ref[sel], np.ones((int(sel.sum()), 1))])
    b = theta_mems[sel]
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    m = sol[:3].T
    resid = b - a @ sol
    s2 = np.sum(resid**2, axis=0) / max(b.shape[0] - 4, 1)          # per MEMS axis
    cov_cols = np.linalg.pinv(a.T @ a)[:3, :3]
    stderr = np.sqrt(np.outer(s2, np.diag(cov_cols)))               # of m[i, j]
    dev_m = np.abs(m - np.eye(3))
    # a deviation counts where the drive determines the element (AXIS_SIGNIFICANCE)
    signif = dev_m > AXIS_SIGNIFICANCE * stderr
    dev = float(np.max(np.where(signif, dev_m, 0.0)))
    return {"matrix": m.tolist(), "stderr": stderr.tolist(),
            "max_deviation_from_identity": dev,
            "determinant": float(np.linalg.det(m)), "intervals": int(sel.sum()),
            "consistent": dev <= AXIS_TOLERANCE}


def describe_map(m) -> str:
    """Words for an axis map: which MEMS axis measures which reference axis, sign flips, or
    the rotation angle from the declared mounting."""
    m = np.asarray(m, float)
    perm = np.rint(m)
    # A permutation within what scale factors and misalignments explain; anything further
    # from one (an identity with 10 % off-diagonals) is a rotation and described by its angle.
    if np.all(np.abs(m - perm) < 2 * AXIS_TOLERANCE) \
            and np.all(np.abs(perm).sum(axis=0) == 1) and np.all(np.abs(perm).sum(axis=1) == 1):
        parts = []
        axes = "xyz"
        for i in range(3):
            j = int(np.argmax(np.abs(perm[i])))
            if j != i:
                parts.append(f"MEMS {axes[i]} measures the reference's {axes[j]}")
            if perm[i, j] < 0:
                parts.append(f"MEMS {axes[i]} is sign-flipped")
        return "; ".join(parts) or "identity"
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    ang = float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))
    mirrored = np.linalg.det(m) < 0
    return (f"the MEMS axes are turned by {ang:.1f} deg from the declared mounting"
            + (" and mirrored (det < 0: axes swapped or one sign-flipped)" if mirrored
               else ""))


def _skew_rows(w: np.ndarray) -> np.ndarray:
    """[w x] for rows w (K, 3) -> (K, 3, 3)."""
    a = np.zeros((w.shape[0], 3, 3))
    a[:, 0, 1], a[:, 0, 2] = -w[:, 2], w[:, 1]
    a[:, 1, 0], a[:, 1, 2] = w[:, 2], -w[:, 0]
    a[:, 2, 0], a[:, 2, 1] = -w[:, 1], w[:, 0]
    return a


def lever_arm_error(rot_be: np.ndarray, dvel_b: np.ndarray, gravity_e: np.ndarray,
                    dt_s: np.ndarray, vel_e: np.ndarray, rate_b: np.ndarray,
                    use: np.ndarray) -> dict | None:
    """dl (MEMS axes, m), the true lever arm minus the declared one, from the velocity
    change of each keyframe interval: the MEMS's (``R_k dvel_k + g dt``, its preintegrated
    velocity increment in ECEF) against the reference's moved to the MEMS sensor with the
    declared arm; what remains is ``R_k+1 (omega_k+1 x dl) - R_k (omega_k x dl)``.
    rot_be (K+1, 3, 3) MEMS body to ECEF from the reference; dvel_b (K, 3); gravity_e (K, 3);
    dt_s (K,); vel_e (K+1, 3) the reference velocity at the sensor; rate_b (K+1, 3) body
    rates relative to the Earth; use (K,) intervals with the reference at both ends. None
    without enough turning. ``significant``: |dl| above LEVER_ARM_MIN_M and dl beyond
    LEVER_ARM_SIGMA of the fit (its Mahalanobis length)."""
    turn = np.linalg.norm(rate_b[1:] - rate_b[:-1], axis=1) > LEVER_ARM_MIN_TURN_RAD_S
    sel = use & turn
    if sel.sum() < 20:
        return None
    r = (np.einsum("kij,kj->ki", rot_be[:-1], dvel_b) + gravity_e * dt_s[:, None]
         - (vel_e[1:] - vel_e[:-1]))
    sk = _skew_rows(rate_b)
    a = np.einsum("kij,kjl->kil", rot_be[1:], sk[1:]) - np.einsum("kij,kjl->kil",
                                                                    rot_be[:-1], sk[:-1])
    aa, rr = a[sel].reshape(-1, 3), r[sel].reshape(-1)
    dl, *_ = np.linalg.lstsq(aa, rr, rcond=None)
    resid = rr - aa @ dl
    s2 = float(resid @ resid / max(rr.size - 3, 1))
    info = aa.T @ aa / s2
    sig = np.sqrt(np.diag(np.linalg.inv(info)))
    size = float(np.linalg.norm(dl))
    signif = size > LEVER_ARM_MIN_M and float(dl @ info @ dl) > LEVER_ARM_SIGMA**2
    return {"error_mems_axes_m": dl.tolist(), "sigma_m": sig.tolist(),
            "covariance_m2": np.linalg.inv(info).tolist(), "norm_m": size,
            "intervals": int(sel.sum()), "significant": signif}


def prior_conflicts(value: np.ndarray, prior_mean: np.ndarray, prior_sigma: np.ndarray,
                    names: list[str]) -> list[dict]:
    """Coefficients more than PRIOR_CONFLICT_SIGMA prior sigmas from the prior mean."""
    z = (np.asarray(value) - prior_mean) / prior_sigma
    idx = np.flatnonzero(np.abs(z) > PRIOR_CONFLICT_SIGMA)
    return [{"name": names[i], "prior_sigmas": float(z[i])}
            for i in idx[np.argsort(-np.abs(z[idx]))]]
