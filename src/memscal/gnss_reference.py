"""Calibration against GNSS alone: a log with ``/gnss/fix`` and no reference INS (or one
whose attitude is absent) becomes a log whose reference is the GNSS antenna's position and
velocity, with the MEMS attitude from an in-motion alignment (memscal.nav.gnss_alignment)
standing in for the attitude no receiver gives.

That attitude is never an observation: the estimators run with the attitude factors off
(``use_attitude=False``) and take it only as their starting point and for the directions
of the lever arm and the Earth terms, which they then re-evaluate with their own attitude.
The GNSS errors are white, with the receiver's sigmas (``GNSS_ERROR_MODEL``: a correlation
time of 1 ms makes each fix its own absolute factor); the self-tuning (memscal.graph.
reference_fit) scales them where the residuals say the receiver's sigmas are wrong.

Frames: the GNSS antenna takes the reference INS's place in LogMetadata: ``lever_arm_m`` is
the MEMS origin relative to the antenna, in vehicle axes (FRD), ``mounting_rpy_rad`` the
MEMS axes relative to the vehicle; the stand-in attitude is the vehicle's, body-to-NED.

Public names: GNSS_ERROR_MODEL, GNSS_IMU_SUBSTEPS, reference_kind, with_gnss_reference,
gnss_config.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from memscal import reference_model as REF
from memscal.errors import MemscalError
from memscal.io.records import CalibrationLog, ImuSamples, ReferenceNav
from memscal.nav import gnss_alignment, transform

#: Receiver sigmas where the file gives none: single-point position (N, E, D m) and Doppler
#: velocity (m/s); RTK fixes carry their own.
GNSS_POS_SIGMA_M = (gnss_alignment.DEFAULT_POS_SIGMA_M, gnss_alignment.DEFAULT_POS_SIGMA_M,
                    2.0 * gnss_alignment.DEFAULT_POS_SIGMA_M)
GNSS_VEL_SIGMA_M_S = (0.05, 0.05, 0.1)
#: A tau of 1 ms: consecutive fixes (>= 0.05 s apart) are uncorrelated (phi = e^-50).
WHITE_TAU_S = 1e-3

GNSS_ERROR_MODEL = REF.ReferenceErrorModel(
    pos=REF.FamilyErrors(WHITE_TAU_S, GNSS_POS_SIGMA_M, 1e-3, gm_scale=0.0, white_scale=1.0),
    vel=REF.FamilyErrors(WHITE_TAU_S, GNSS_VEL_SIGMA_M_S, 1e-4, gm_scale=0.0,
                         white_scale=1.0))

#: The coarse time-offset search is applied where its sigma is at most this, s (position-
#: differenced single-point fixes give ~0.6 s: nothing); its sigma is then the prior of
#: the estimators' own offset estimate (at least their default).
COARSE_MAX_SIGMA_S = 0.1
#: Sub-blocks per interval of the smoother's IMU factors against GNSS alone (memscal.graph.
#: config.SmootherConfig.imu_substeps: gtsam's bias Jacobians 1.25 % off instead of 5 %).
GNSS_IMU_SUBSTEPS = 40
#: Sigma of the stand-in attitude, rad (the alignment's errors: median 0.1-0.4 deg, at most
#: 1.4 deg seen on simulated drives); never an observation, the filter's initial sigma.
STAND_IN_ATT_SIGMA_RAD = 0.03


def reference_kind(log: CalibrationLog) -> str:
    """"ins" (a reference with attitude), "gnss" (GNSS fixes only, or a reference without
    attitude beside them; also a log with_gnss_reference made) or "none"."""
    if log.metadata.extra.get("reference_kind") == "gnss" and log.reference is not None:
        return "gnss"
    ref = log.reference
    if ref is not None and len(ref) and np.all(np.isfinite(ref.quat_bn)):
        return "ins"
    if log.gnss is not None and len(log.gnss) >= 3:
        return "gnss"
    return "none"


def with_gnss_reference(log: CalibrationLog, estimate_offset: bool = True,
                        vehicle: str | None = None) -> CalibrationLog:
    """The log with its GNSS fixes as the reference (see the module docstring); a log whose
    reference has an attitude is returned as it is. MemscalError if it has neither, or if
    the drive never accelerates enough to find the heading. ``estimate_offset``: the MEMS-
    to-GNSS time offset is searched first (memscal.nav.gnss_alignment.estimate_time_offset,
    +-0.5 s around the declared one, with a sigma from its misfit) and, where its sigma is
    at most COARSE_MAX_SIGMA_S, declared in the copy's metadata; the estimators estimate the
    rest with that sigma as their prior (gnss_config)."""
    kind = reference_kind(log)
    if kind == "ins" or log.metadata.extra.get("reference_kind") == "gnss":
        return log                           # a reference INS, or made here already
    if kind == "none":
        raise MemscalError("the log has no reference: neither /reference/nav with attitude "
                           "nor /gnss/fix")
    meta, gnss = log.metadata, log.gnss
    declared = meta.mems_time_offset_s
    offset = declared or 0.0
    coarse, coarse_sigma, applied = None, None, False
    c_mount = transform.euler_to_dcm(*meta.mounting_rpy_rad)       # MEMS -> vehicle
    arm_b = -(c_mount.T @ meta.lever_arm_m)          # the antenna from the MEMS, MEMS axes
    try:
        vm = None
        # with a vehicle, twice where its mounting turns the lever arm: the offset search
        # and the alignment both carry the arm's velocity (a 180 deg error: 50 ms off)
        for _ in range(2 if vehicle is not None else 1):
            offset = declared or 0.0
            coarse, coarse_sigma, applied = None, None, False
            if estimate_offset:
                mems = ImuSamples(log.mems.time_s + offset, log.mems.dtheta_rad,
                                  log.mems.dvel_m_s)
                found = gnss_alignment.estimate_time_offset(mems, gnss, arm_b)
                if found is not None:
                    coarse, coarse_sigma = found
                    applied = coarse_sigma <= COARSE_MAX_SIGMA_S
                    offset += coarse if applied else 0.0
            mems = ImuSamples(log.mems.time_s + offset, log.mems.dtheta_rad,
                              log.mems.dvel_m_s)
            al = gnss_alignment.align(mems, gnss, arm_b)
            if vehicle is None:
                break
            vm, c_new = _vehicle_mounting(al, gnss, meta)
            if vm is None:
                break
            # the arm's direction in MEMS axes moved by more than 2 cm: search again
            moved = not np.allclose(c_new.T @ meta.lever_arm_m, c_mount.T @ meta.lever_arm_m,
                                    atol=0.02)
            c_mount = c_new
            if not moved:
                break
            arm_b = -(c_mount.T @ meta.lever_arm_m)
    except ValueError as exc:
        raise MemscalError(f"GNSS-only calibration: {exc}") from None
    keep = np.isin(gnss.time_s, al.time_s)
    c_bn_vehicle = transform.quat_to_dcm(al.quat_bn) @ c_mount.T
    vel = gnss_alignment.gnss_velocity_ned(gnss)[keep]
    n = int(keep.sum())
    reference = ReferenceNav(
        gnss.time_s[keep], gnss.lat_rad[keep], gnss.lon_rad[keep], gnss.height_m[keep], vel,
        transform.dcm_to_quat(c_bn_vehicle),
        pos_sigma_m=(gnss.pos_sigma_m[keep] if gnss.pos_sigma_m is not None
                     else np.tile(GNSS_POS_SIGMA_M, (n, 1))),
        vel_sigma_m_s=(gnss.vel_sigma_m_s[keep] if gnss.vel_sigma_m_s is not None
                       else np.tile(GNSS_VEL_SIGMA_M_S, (n, 1))),
        att_sigma_rad=np.full((n, 3), STAND_IN_ATT_SIGMA_RAD))
    extra = dict(meta.extra)
    extra["reference_kind"] = "gnss"
    extra["gnss_alignment"] = {
        "windows": al.windows, "aligned_windows": al.aligned_windows,
        "rest_spans_s": al.rest, "gyro_bias_rad_s": al.gyro_bias_rad_s.tolist(),
        # the same test that chose the velocities above (a NaN in them: differenced)
        "receiver_velocity": gnss_alignment.difference_half_span_s(gnss) == 0.0,
        "time_offset_declared_by_log_s": declared, "time_offset_coarse_s": coarse,
        "time_offset_coarse_sigma_s": coarse_sigma, "time_offset_coarse_applied": applied,
        "vehicle": vehicle, "vehicle_mounting": vm}
    mount = meta.mounting_rpy_rad if vm is None else np.asarray(vm["rpy_rad"])
    return replace(log, metadata=replace(meta, extra=extra, reference_rate_hz=meta.gnss_rate_hz,
                                         mems_time_offset_s=offset if estimate_offset
                                         else declared, mounting_rpy_rad=mount),
                   reference=reference, reference_imu=None)


def _vehicle_mounting(al, gnss, meta) -> tuple[dict | None, np.ndarray | None]:
    """The coarse MEMS-to-vehicle mounting (memscal.vehicle) as the report keeps it (JSON:
    lists), and its DCM; (None, None) where the drive is too slow for it."""
    from memscal import mounting as mt
    from memscal.vehicle import coarse_vehicle_mounting

    vel = gnss_alignment.gnss_velocity_ned(gnss)[np.isin(gnss.time_s, al.time_s)]
    got = coarse_vehicle_mounting(al.quat_bn, vel, al.aligned)
    if got is None:
        return None, None
    c_dec = transform.euler_to_dcm(*meta.mounting_rpy_rad)
    return ({"rpy_rad": got["rpy_rad"].tolist(), "epochs": got["epochs"],
             "scatter_deg": got["scatter_deg"],
             "declared_rpy_rad": np.asarray(meta.mounting_rpy_rad, float).tolist(),
             "change_from_declared_deg": float(np.degrees(np.linalg.norm(
                 mt.rotation_error(c_dec, got["c_mount"]))))}, got["c_mount"])


def gnss_config(cfg, log: CalibrationLog):
    """A smoother (memscal.graph.SmootherConfig) or filter (memscal.ekf.EkfConfig)
    configuration for a GNSS reference: the GNSS error model, velocities only where the
    receiver gave them, the time offset's prior widened to what the coarse search leaves;
    the smoother without attitude factors, the filter without the increment observations
    (Z_Theta would compare the stand-in attitude, made from the MEMS's own rotations, with
    the MEMS; Z_Va the same GNSS velocities Z_V already uses); its initial attitude
    uncertainty is the stand-in's reported sigma."""
    al = log.metadata.extra.get("gnss_alignment", {})
    has_vel = bool(al.get("receiver_velocity"))
    offset_sigma = cfg.time_offset_sigma_s
    if al.get("time_offset_coarse_applied"):
        offset_sigma = max(offset_sigma, al["time_offset_coarse_sigma_s"])
    common = {"reference": GNSS_ERROR_MODEL, "use_velocity": cfg.use_velocity and has_vel,
              "time_offset_sigma_s": offset_sigma}
    if hasattr(cfg, "use_theta"):
        return replace(cfg, use_theta=False, use_va=False, **common)
    common["imu_substeps"] = max(cfg.imu_substeps, GNSS_IMU_SUBSTEPS)
    if getattr(cfg, "vehicle", None) is not None:
        common.update(_vehicle_fields(cfg, log))
    return replace(cfg, use_attitude=False, **common)


def _vehicle_fields(cfg, log: CalibrationLog) -> dict:
    """A car's smoother settings (memscal.vehicle): the mounting estimated about the coarse
    one, the stops used (standing where the GNSS speed stays below four times its noise)."""
    from memscal.graph.groups import DEFAULT_GROUPS

    groups = tuple(cfg.estimate_groups or DEFAULT_GROUPS)
    if "mounting" not in groups:
        groups += ("mounting",)
    noise = gnss_alignment.DIFFERENCED_VELOCITY_SIGMA_M_S
    if log.metadata.extra.get("gnss_alignment", {}).get("receiver_velocity"):
        noise = float(np.median(log.reference.vel_sigma_m_s[:, :2]))
    return {"estimate_groups": groups, "use_standstill": True,
            "standstill_speed_m_s": max(cfg.standstill_speed_m_s, 4.0 * noise)}
