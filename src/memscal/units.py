"""Unit constants: the one place where a non-SI unit is converted to SI.

Every file format and variable inside memscal is SI (rad, rad/s, m, m/s, m/s^2, s); these
multiply a value given in the named unit to give it in SI (``0.5 * DEG_H`` rad/s) and divide
an SI value for printing (``bias_rad_s / DEG_H`` deg/h).

Public names: DEG, DEG_S, DEG_H, DEG_SQRT_H, ARCSEC, G0, MG, UG, M_S_SQRT_H.
"""

from __future__ import annotations

import math

#: 1 deg in rad.
DEG = math.pi / 180.0
#: 1 deg/s in rad/s.
DEG_S = DEG
#: 1 deg/h in rad/s.
DEG_H = DEG / 3600.0
#: 1 deg/sqrt(h) in rad/sqrt(s).
DEG_SQRT_H = DEG / 60.0
#: 1 arcsecond in rad.
ARCSEC = DEG / 3600.0
#: Standard gravity, m/s^2 (the g of accelerometer data sheets).
G0 = 9.80665
#: 1 mg and 1 ug in m/s^2 (standard gravity).
MG = G0 * 1e-3
UG = G0 * 1e-6
#: 1 m/s/sqrt(h) in m/s/sqrt(s).
M_S_SQRT_H = 1.0 / 60.0
