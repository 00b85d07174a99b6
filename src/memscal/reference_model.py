"""What both estimators (the smoother, memscal.graph, and the filter, memscal.ekf) assume of
the reference INS/GNSS where its log does not say. SI units.

Its output errors are first-order Gauss-Markov (position, velocity, attitude) with these
correlation times, and with these sigmas where the log reports none (position and velocity
north, east, down; attitude roll, pitch, heading, taken as small rotations about N, E, D);
each observation also has a white floor (rounding, interpolation, time tagging). Its own IMU
is navigation grade (BINS-500NS class): white noise and a constant bias of these sigmas.
The MEMS's time offset against the reference clock, beyond what the log declares, has a
broad prior.

``ReferenceErrorModel`` holds all of it as one value, the type of both estimators'
``reference`` setting (memscal.graph.SmootherConfig, memscal.ekf.EkfConfig); the smoother's
adaptation (memscal.graph.reference_fit) returns a changed copy.

Public names: FamilyErrors, ReferenceErrorModel, FAMILIES, the constants below.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from memscal.units import DEG_H, DEG_SQRT_H, M_S_SQRT_H, MG

POS_TAU_S = 300.0
VEL_TAU_S = 60.0
ATT_TAU_S = 300.0
POS_SIGMA_M = (0.5, 0.5, 1.0)
VEL_SIGMA_M_S = (0.01, 0.01, 0.02)
ATT_SIGMA_RAD = (1e-4, 1e-4, 3e-4)
POS_FLOOR_M = 5e-3
VEL_FLOOR_M_S = 1e-4
ATT_FLOOR_RAD = 1e-6
GYRO_ARW_RAD_SQRT_S = 0.002 * DEG_SQRT_H
ACCEL_VRW_M_S_SQRT_S = 0.005 * M_S_SQRT_H
GYRO_BIAS_SIGMA_RAD_S = 0.01 * DEG_H
ACCEL_BIAS_SIGMA_M_S2 = 0.02 * MG
#: Prior sigma of the MEMS-to-reference time offset residual (on top of the declared
#: ``mems_time_offset_s``), s: host-stamped logs lag by up to tens of ms.
MEMS_TIME_OFFSET_SIGMA_S = 0.01

#: The reference's output error families: attitude (rad), position (m), velocity (m/s).
FAMILIES = ("att", "pos", "vel")


@dataclass(frozen=True)
class FamilyErrors:
    """One family of the reference's output errors, per NED axis (attitude: small rotations
    about N, E, D, rad; position m; velocity m/s): a first-order Gauss-Markov part of
    ``gm_scale`` times the reported sigma (``default_sigma`` where the log reports none) with
    correlation time ``tau_s``, a white part of ``white_scale`` times that sigma, and a white
    ``floor`` of the family's unit (rounding, interpolation, time tagging)."""

    tau_s: float
    default_sigma: tuple[float, float, float]
    floor: float
    gm_scale: float = 1.0
    white_scale: float = 0.0


@dataclass(frozen=True)
class ReferenceErrorModel:
    """The reference INS/GNSS as the estimators model it: its output error families and its
    own IMU (white noise densities, rad/sqrt(s) and m/s/sqrt(s); constant biases with these
    prior sigmas, rad/s and m/s^2)."""

    att: FamilyErrors = FamilyErrors(ATT_TAU_S, ATT_SIGMA_RAD, ATT_FLOOR_RAD)
    pos: FamilyErrors = FamilyErrors(POS_TAU_S, POS_SIGMA_M, POS_FLOOR_M)
    vel: FamilyErrors = FamilyErrors(VEL_TAU_S, VEL_SIGMA_M_S, VEL_FLOOR_M_S)
    gyro_noise_rad_sqrt_s: float = GYRO_ARW_RAD_SQRT_S
    accel_noise_m_s_sqrt_s: float = ACCEL_VRW_M_S_SQRT_S
    gyro_bias_sigma_rad_s: float = GYRO_BIAS_SIGMA_RAD_S
    accel_bias_sigma_m_s2: float = ACCEL_BIAS_SIGMA_M_S2

    def family(self, name: str) -> FamilyErrors:
        """The family "att" | "pos" | "vel"."""
        return getattr(self, name)

    def with_family(self, name: str, **changes) -> ReferenceErrorModel:
        """A copy with fields of one family changed."""
        return replace(self, **{name: replace(self.family(name), **changes)})
