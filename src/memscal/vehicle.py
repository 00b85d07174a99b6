"""The vehicle that carries the MEMS unit, where calibrating against GNSS alone (``--vehicle
car``): a car does not slide sideways nor lift off, and stands still at stops.

- **Non-holonomic constraints (NHC).** At the car's no-slip point (the rear axle's centre),
  the velocity in vehicle axes (FRD) has no lateral or vertical component. The smoother
  (memscal.graph.factors.nonholonomic_factor) applies it at every keyframe, white with
  ``nhc_sigma_m_s`` (suspension pitch, slip in turns: a few cm/s on a saloon car), on

      P C_vm (R_em^T v_e - w_m x r_m) = 0,    P = rows (y, z)

  with ``C_vm`` the MEMS-to-vehicle mounting, ``R_em`` the MEMS attitude, ``v_e`` its ECEF
  velocity, ``w_m`` its body rate relative to the Earth and ``r_m`` the MEMS position
  relative to the no-slip point, in MEMS axes (the MEMS sees ``w x r`` on top of the no-slip
  point's velocity).
- **The mounting.** NHC ties the MEMS axes' pitch and yaw relative to the velocity, so the
  smoother estimates the mounting's small rotation (the ``mounting`` group) about a coarse
  one found here. The roll about the forward axis is not seen by NHC: the coarse roll takes
  the car's mean roll as zero (road bank and body roll average out over a drive), and the
  smoother's sigma of it stays near its prior unless a lever arm makes it visible.
- **Stops.** Zero velocity and no turn while the car stands (the smoother's standstill
  factors), found from the GNSS speed.

Frames: vehicle axes FRD (x forward along the car, z down); mountings are MEMS -> vehicle,
as ``LogMetadata.mounting_rpy_rad``.

Public names: VEHICLES, MIN_SPEED_M_S, coarse_vehicle_mounting.
"""

from __future__ import annotations

import numpy as np

from memscal.nav import transform

#: Vehicle models that ``--vehicle`` takes.
VEHICLES = ("car",)
#: Horizontal speed above which the course over ground gives the vehicle's heading, m/s.
MIN_SPEED_M_S = 5.0


def coarse_vehicle_mounting(quat_bn_mems: np.ndarray, vel_ned_m_s: np.ndarray,
                            aligned: np.ndarray | None = None) -> dict | None:
    """The MEMS-to-vehicle mounting from the MEMS attitude (body-to-NED quaternions at the
    GNSS epochs, memscal.nav.gnss_alignment) and the GNSS velocity there (NED, m/s): at each
    epoch faster than MIN_SPEED_M_S the vehicle's x axis is the velocity (heading the course,
    pitch the flight-path angle), its roll zero; the mounting is the rotation mean of
    ``C_nv^T C_nm`` over those epochs. ``aligned``: epochs to use (the alignment's own
    windows). Returns {"rpy_rad", "c_mount", "epochs", "scatter_deg" (RMS per vehicle axis of
    the epochs about the mean: the roll column is the car's own roll)}, or None with fewer
    than 30 such epochs."""
    v = np.asarray(vel_ned_m_s, float)
    speed = np.hypot(v[:, 0], v[:, 1])
    use = np.isfinite(speed) & (speed > MIN_SPEED_M_S)
    if aligned is not None:
        use &= np.asarray(aligned, bool)
    if use.sum() < 30:
        return None
    yaw = np.arctan2(v[use, 1], v[use, 0])
    pitch = np.arctan2(-v[use, 2], speed[use])
    c_nv = transform.euler_to_dcm(np.zeros_like(yaw), pitch, yaw)
    c_nm = transform.quat_to_dcm(quat_bn_mems[use])
    c_vm = np.einsum("kji,kjl->kil", c_nv, c_nm)          # vehicle <- MEMS, per epoch
    u, _, vt = np.linalg.svd(c_vm.sum(axis=0))
    c = u @ np.diag([1.0, 1.0, np.linalg.det(u) * np.linalg.det(vt)]) @ vt
    dev = np.einsum("kij,lj->kil", c_vm, c)                # C_vm,k C^T: about vehicle axes
    ang = transform.quat_to_rotvec(transform.dcm_to_quat(dev))
    return {"rpy_rad": np.asarray(transform.dcm_to_euler(c), float), "c_mount": c,
            "epochs": int(use.sum()),
            "scatter_deg": np.degrees(np.sqrt(np.mean(ang**2, axis=0))).tolist()}
