"""What both estimators (the smoother, memscal.graph, and the filter, memscal.ekf) assume of
the reference INS/GNSS where its log does not say. SI units.

Its output errors are first-order Gauss-Markov (position, velocity, attitude) with these
correlation times, and with these sigmas where the log reports none (position and velocity
north, east, down; attitude roll, pitch, heading, taken as small rotations about N, E, D);
each observation also has a white floor (rounding, interpolation, time tagging). Its own IMU
is navigation grade (BINS-500NS class): white noise and a constant bias of these sigmas.
The MEMS's time offset against the reference clock, beyond what the log declares, has a
broad prior.

Public names: the constants below.
"""

from __future__ import annotations

from memscal.units import DEG_H, DEG_SQRT_H, M_S_SQRT_H, MG

POS_TAU_S = 300.0
VEL_TAU_S = 60.0
ATT_TAU_S = 300.0
POS_SIGMA_M = (0.5, 0.5, 1.0)
VEL_SIGMA_M_S = (0.01, 0.01, 0.02)
ATT_SIGMA_RAD = (1e-4, 1e-4, 3e-4)
POS_FLOOR_M = 5e-3
VEL_FLOOR_M_S = 1e-4
GYRO_ARW_RAD_SQRT_S = 0.002 * DEG_SQRT_H
ACCEL_VRW_M_S_SQRT_S = 0.005 * M_S_SQRT_H
GYRO_BIAS_SIGMA_RAD_S = 0.01 * DEG_H
ACCEL_BIAS_SIGMA_M_S2 = 0.02 * MG
#: Prior sigma of the MEMS-to-reference time offset residual (on top of the declared
#: ``mems_time_offset_s``), s: host-stamped logs lag by up to tens of ms.
MEMS_TIME_OFFSET_SIGMA_S = 0.01
