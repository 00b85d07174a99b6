"""The mechanization against trajectories whose IMU output is computed in closed form in the
inertial frame (ECI/ECEF vector kinematics), sharing no NED transport-rate, Coriolis or
Euler-rate code with memscal.nav.strapdown or memscal.sim, so a sign error in either shows."""

import numpy as np
import pytest

from memscal.nav import earth, strapdown, transform

OMEGA = np.array([0.0, 0.0, earth.RATE])   # Earth rate in ECEF, rad/s
GL_X = np.array([-np.sqrt(3 / 5), 0.0, np.sqrt(3 / 5)])
GL_W = np.array([5 / 9, 8 / 9, 5 / 9])


def _tangent_basis(lat, lon):
    """North, east, up unit vectors (ECEF) at a geodetic point, from first principles."""
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    return np.cross(up, east), east, up


class Circle:
    """Drive at speed v on a circle of radius rho in the tangent plane at a centre point,
    turning right (clockwise seen from above), body x along the velocity, z down along the
    centre's normal."""

    def __init__(self, lat, lon, h, rho, v):
        self.n, self.e, self.u = _tangent_basis(lat, lon)
        self.rc = transform.geodetic_to_ecef(lat, lon, h)
        self.rho, self.wc = rho, v / rho

    def kinematics(self, t):
        th = self.wc * np.asarray(t)[..., None]
        c, s = np.cos(th), np.sin(th)
        r = self.rc + self.rho * (c * self.n + s * self.e)
        v = self.rho * self.wc * (-s * self.n + c * self.e)
        a = -self.rho * self.wc**2 * (c * self.n + s * self.e)
        x_b = -s * self.n + c * self.e
        z_b = np.broadcast_to(-self.u, x_b.shape)
        y_b = np.cross(z_b, x_b)
        c_be = np.stack([x_b, y_b, z_b], axis=-1)          # body -> ECEF (columns)
        return r, v, a, c_be

    def imu(self, t):
        """True body rate (rad/s) and specific force (m/s^2) in body axes."""
        r, v, a, c_be = self.kinematics(t)
        lat, lon, h = transform.ecef_to_geodetic(r)
        _, _, up = _tangent_basis(lat, lon) if np.ndim(lat) == 0 else (None, None, np.stack(
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1))
        g_e = -earth.normal_gravity(lat, h)[..., None] * up
        f_e = a + 2.0 * np.cross(OMEGA, v) - g_e
        w_ib_b = np.einsum("...ji,j->...i", c_be, OMEGA) + np.array([0.0, 0.0, self.wc])
        return w_ib_b, np.einsum("...ji,...j->...i", c_be, f_e)

    def nav_state(self, t):
        r, v, _, c_be = self.kinematics(np.array([t]))
        lat, lon, h = transform.ecef_to_geodetic(r[0])
        c_en = transform.dcm_ecef_to_ned(lat, lon)
        q = transform.dcm_to_quat(c_en @ c_be[0])
        return strapdown.NavState(t, float(lat), float(lon), float(h), c_en @ v[0], q)


def _increments(model, t):
    half = 0.5 * np.diff(t)
    nodes = 0.5 * (t[1:] + t[:-1])[:, None] + half[:, None] * GL_X
    w, f = model.imu(nodes)
    return (np.einsum("kji,j->ki", w, GL_W) * half[:, None],
            np.einsum("kji,j->ki", f, GL_W) * half[:, None])


@pytest.mark.parametrize("lat_deg", [59.9, -33.9])
def test_circle_one_hour_matches_closed_form(lat_deg):
    model = Circle(np.deg2rad(lat_deg), np.deg2rad(30.3), 120.0, rho=150.0, v=12.0)
    dt = 0.005
    t = np.arange(0.0, 3600.0 + dt / 2, dt)
    dth, dv = _increments(model, t)
    # sample k (k >= 1) covers (t[k-1], t[k]]; sample 0 is only the coning 'previous sample'
    dth = np.vstack([dth[:1], dth])
    dv = np.vstack([dv[:1], dv])
    sol = strapdown.integrate(model.nav_state(0.0), t, dth, dv, vertical="free")
    r_true, v_true, _, c_be = model.kinematics(t[-1:])
    r_nav = transform.geodetic_to_ecef(sol.lat_rad[-1], sol.lon_rad[-1], sol.height_m[-1])
    assert np.linalg.norm(r_nav - r_true[0]) < 0.05         # m after one hour (1.3 mm seen)
    c_en = transform.dcm_ecef_to_ned(sol.lat_rad[-1], sol.lon_rad[-1])
    assert np.linalg.norm(sol.vel_ned_m_s[-1] - c_en @ v_true[0]) < 1e-4   # m/s
    c_err = transform.quat_to_dcm(sol.quat_bn[-1]).T @ (c_en @ c_be[0])
    assert np.linalg.norm(transform.quat_to_rotvec(transform.dcm_to_quat(c_err))) < 1e-9


def test_stationary_one_hour_stays_put():
    lat, lon, h = np.deg2rad(55.75), np.deg2rad(37.6), 150.0
    c_nb = transform.euler_to_dcm(0.02, -0.03, 2.0)
    w_b = c_nb.T @ earth.earth_rate_ned(lat)
    f_b = -c_nb.T @ earth.gravity_ned(lat, h)
    n, dt = 720_001, 0.005
    t = np.arange(n) * dt
    sol = strapdown.integrate(strapdown.NavState(0.0, lat, lon, h, np.zeros(3),
                                                 transform.dcm_to_quat(c_nb)),
                              t, np.tile(w_b * dt, (n, 1)), np.tile(f_b * dt, (n, 1)))
    m, rn = earth.principal_radii(lat)
    assert abs(sol.lat_rad[-1] - lat) * m < 1e-3
    assert abs(sol.lon_rad[-1] - lon) * rn * np.cos(lat) < 1e-3
    assert abs(sol.height_m[-1] - h) < 1e-2
    assert np.abs(sol.vel_ned_m_s).max() < 1e-5


def test_east_gyro_bias_gives_schuler_error():
    """A stationary unit with a constant drift about east: the classic single-axis result
    dN(t) = R eps (t - sin(ws t) / ws) (Titterton & Weston, sec. 12.3) to within the
    Earth-rate coupling, with the sign that the tilt makes the unit move north... or south:
    the test states it explicitly (north error = -R eps_E (t - sin(ws t)/ws))."""
    lat, lon, h = np.deg2rad(1.0), 0.0, 0.0      # near the equator: Foucault coupling small
    c_nb = np.eye(3)                             # body axes = NED
    eps = 0.1 * np.pi / 180 / 3600               # 0.1 deg/h about east (body y)
    w_b = earth.earth_rate_ned(lat) + np.array([0.0, eps, 0.0])
    f_b = -earth.gravity_ned(lat, h)
    n, dt = 360_001, 0.01
    t = np.arange(n) * dt
    sol = strapdown.integrate(strapdown.NavState(0.0, lat, lon, h, np.zeros(3),
                                                 transform.dcm_to_quat(c_nb)),
                              t, np.tile(w_b * dt, (n, 1)), np.tile(f_b * dt, (n, 1)),
                              vertical="aided", aid_height_m=np.zeros(n),
                              aid_vel_down_m_s=np.zeros(n))
    m, _ = earth.principal_radii(lat)
    ws = np.sqrt(earth.normal_gravity(lat, h) / earth.A)
    expected = -earth.A * eps * (t[-1] - np.sin(ws * t[-1]) / ws)
    north = (sol.lat_rad[-1] - lat) * m
    # a positive rotation about east tilts the platform so that gravity leaks into -north
    assert north == pytest.approx(expected, rel=0.05)
