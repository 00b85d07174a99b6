"""Earth model and rotation utilities against published values and first principles."""

import numpy as np
import pytest

from memscal.nav import earth, transform


def test_normal_gravity_published_values():
    # WGS-84 (NIMA TR8350.2): equator 9.7803253359, pole 9.8321849378 m/s^2
    assert earth.normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert earth.normal_gravity(np.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    # free-air gradient ~ -3.086e-6 s^-2 at mid latitudes
    grad = (earth.normal_gravity(0.8, 1000.0) - earth.normal_gravity(0.8, 0.0)) / 1000.0
    assert grad == pytest.approx(-3.086e-6, rel=0.01)


def test_radii_of_curvature():
    m, n = earth.principal_radii(0.0)
    assert n == pytest.approx(earth.A)
    assert m == pytest.approx(earth.A * (1 - earth.E2))
    m, n = earth.principal_radii(np.pi / 2)
    assert m == pytest.approx(n)            # at the pole both equal a^2 / b
    assert n == pytest.approx(earth.A**2 / earth.B)


def test_geodetic_ecef_round_trip_and_known_point():
    lat = np.array([0.0, 0.5, -1.2, 1.5])
    lon = np.array([0.0, 2.0, -3.0, 0.3])
    h = np.array([0.0, 1500.0, -50.0, 8000.0])
    r = transform.geodetic_to_ecef(lat, lon, h)
    np.testing.assert_allclose(r[0], [earth.A, 0.0, 0.0])
    lat2, lon2, h2 = transform.ecef_to_geodetic(r)
    np.testing.assert_allclose(lat2, lat, atol=1e-12)
    np.testing.assert_allclose(lon2, lon, atol=1e-12)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def test_ned_axes_point_where_they_should():
    lat, lon = np.deg2rad(60.0), np.deg2rad(30.0)
    c_ne = transform.dcm_ecef_to_ned(lat, lon).T
    r = transform.geodetic_to_ecef(lat, lon, 0.0)
    # down points towards the Earth's interior and along the ellipsoid normal
    r_up = transform.geodetic_to_ecef(lat, lon, 10.0)
    np.testing.assert_allclose((r - r_up) / 10.0, c_ne[:, 2], atol=1e-9)
    # north is the direction of increasing latitude
    r_n = transform.geodetic_to_ecef(lat + 1e-7, lon, 0.0)
    np.testing.assert_allclose((r_n - r) / np.linalg.norm(r_n - r), c_ne[:, 0], atol=1e-6)
    # Earth rate in NED equals the ECEF z axis rate rotated into NED
    np.testing.assert_allclose(earth.earth_rate_ned(lat),
                               transform.dcm_ecef_to_ned(lat, lon) @ [0, 0, earth.RATE])


def test_transport_rate_of_a_car_driving_east_and_north():
    lat, h = np.deg2rad(45.0), 0.0
    m, n = earth.principal_radii(lat)
    w = earth.transport_rate_ned(lat, h, np.array([0.0, 20.0, 0.0]))
    # driving east on a parallel: the NED frame turns about north (+) and about down (-)
    assert w[0] == pytest.approx(20.0 / n) and w[2] == pytest.approx(-20.0 / n)
    w = earth.transport_rate_ned(lat, h, np.array([20.0, 0.0, 0.0]))
    assert w[1] == pytest.approx(-20.0 / m)


def test_euler_conventions_rotate_body_axes_as_expected():
    # yaw +90 deg: body forward points east
    np.testing.assert_allclose(transform.euler_to_dcm(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0],
                               atol=1e-15)
    # pitch +30 deg: nose up, so body forward has a negative down component
    fwd = transform.euler_to_dcm(0, np.deg2rad(30), 0) @ [1, 0, 0]
    assert fwd[2] == pytest.approx(-0.5)
    # roll +30 deg: right wing down
    right = transform.euler_to_dcm(np.deg2rad(30), 0, 0) @ [0, 1, 0]
    assert right[2] == pytest.approx(0.5)


def test_quaternion_dcm_euler_rotvec_consistency():
    rng = np.random.default_rng(0)
    e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(200, 3))
    q = transform.euler_to_quat(e[:, 0], e[:, 1], e[:, 2])
    c = transform.euler_to_dcm(e[:, 0], e[:, 1], e[:, 2])
    np.testing.assert_allclose(transform.quat_to_dcm(q), c, atol=1e-14)
    np.testing.assert_allclose(transform.dcm_to_quat(c), q, atol=1e-12)
    np.testing.assert_allclose(transform.dcm_to_euler(c), e, atol=1e-10)
    phi = rng.normal(size=(200, 3))
    np.testing.assert_allclose(transform.quat_to_rotvec(transform.quat_from_rotvec(phi)),
                               np.where(np.linalg.norm(phi, axis=1, keepdims=True) <= np.pi,
                                        phi, transform.quat_to_rotvec(
                                            transform.quat_from_rotvec(phi))), atol=1e-12)
    # composition: q(a) * q(b) equals C(a) C(b)
    qa, qb = q[:100], q[100:]
    np.testing.assert_allclose(transform.quat_to_dcm(transform.quat_mult(qa, qb)),
                               c[:100] @ c[100:], atol=1e-13)
    # Rodrigues: rotation by a small vector about z moves x towards y
    np.testing.assert_allclose(transform.dcm_from_rotvec([0, 0, 1e-3]) @ [1, 0, 0],
                               [np.cos(1e-3), np.sin(1e-3), 0], atol=1e-15)
