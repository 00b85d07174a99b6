"""The agile (handheld or drone-like) trajectory, sim.trajectory.AgileKinematics/make_agile:
analytic derivatives against finite differences, exact rest during the stops, every axis
excited in an independent simulation, and the ideal unit navigating it freely."""

import functools

import numpy as np
import pytest

from conftest import with_truth_reference
from memscal.nav.free_inertial import free_inertial
from memscal.sim import imu, trajectory
from memscal.sim.independent import IndependentConfig, StreamTiming, simulate_independent

ARM = (0.8, -0.4, -0.3)
FLIP = (180.0, -7.0, 185.0)


@functools.lru_cache(maxsize=1)
def _drive():
    return trajectory.make_agile(np.random.default_rng(11), driving_s=900.0, stationary_s=60.0)


@functools.lru_cache(maxsize=2)
def _sim(**kw):
    return simulate_independent(IndependentConfig(profile="ideal", trajectory="agile",
                                                  driving_s=240.0, stationary_s=60.0, **kw))


def _ramp_edges(kin):
    b = kin.blend_s
    return np.concatenate([kin.move_starts, kin.move_starts + b, kin.move_ends - b,
                           kin.move_ends])


def test_analytic_derivatives_match_finite_differences():
    """Central differences with h = 1e-3 s are off by h^2/6 |f'''| plus rounding
    eps |f| / h: third derivatives here are below ~30 (m/s^3, m/s^4, rad/s^3), so the
    truncation is < 5e-6 and rounding (|f| < 1e3) < 1e-10; the check allows 1e-5. The times
    include both ends of every C3 ramp, where a wrong blend would show first."""
    drive = _drive()
    kin = drive.kinematics
    rng = np.random.default_rng(0)
    edges = _ramp_edges(kin)
    t = np.concatenate([rng.uniform(0.0, drive.duration_s, 4000), edges,
                        edges + 2e-3, edges - 2e-3])
    h = 1e-3
    v, vp, vm = kin.vehicle(t), kin.vehicle(t + h), kin.vehicle(t - h)
    dpos = (kin.displacement_ned(t + h) - kin.displacement_ned(t - h)) / (2 * h)
    dvel = (vp["vel_ned"] - vm["vel_ned"]) / (2 * h)
    deul = (vp["euler"] - vm["euler"]) / (2 * h)
    tol = 1e-5
    assert np.abs(dpos - v["vel_ned"]).max() < tol
    assert np.abs(dvel - v["acc_ned"]).max() < tol
    assert np.abs(deul - v["euler_rate"]).max() < tol
    # and the signals are large enough for the check to mean something
    assert np.abs(v["vel_ned"][:, :2]).max() > 1.5 and np.abs(v["euler_rate"]).max() > 0.5


def test_quadrature_position_matches_the_closed_form_displacement():
    """The truth pipeline integrates vel_ned by Gauss-Legendre quadrature: its height must
    equal the closed-form displacement (3-node quadrature at 100 Hz: error << 1e-9 m)."""
    drive = _drive()
    t = np.arange(0.0, drive.duration_s, 0.01)
    traj, _ = imu.true_trajectory(drive.kinematics, t, np.deg2rad(50.0), 0.0, 100.0)
    down = drive.kinematics.displacement_ned(t)[:, 2]
    assert np.abs(traj.height_m - (100.0 - down)).max() < 1e-8
    assert np.ptp(down) > 1.0                                # it does climb and descend


def test_exactly_at_rest_during_the_alignment_and_the_stops():
    drive = _drive()
    kin = drive.kinematics
    assert drive.stops[0] == (0.0, 60.0) and drive.stationary_end_s == 60.0
    assert len(drive.stops) >= 5                             # a stop every few minutes
    for a, b in drive.stops[1:-1]:
        assert 10.0 <= b - a <= 20.0 + 1e-9
    for a, b in drive.stops:
        t = np.linspace(a, b, 501)
        v = kin.vehicle(t)
        for key in ("vel_ned", "acc_ned", "euler_rate"):
            assert np.all(v[key] == 0.0), (a, key)
        assert np.all(v["euler"] == v["euler"][0]), a       # constant attitude, bit for bit
    moving = kin.vehicle(np.array([s + 0.5 * kin.blend_s for s in kin.move_starts]))
    assert np.all(np.linalg.norm(moving["euler_rate"], axis=1) > 0.0)


def test_attitude_and_velocity_stay_in_their_envelope():
    """Pitch never near +-90 deg (Euler angles stay valid), tilts of tens of degrees, yaw
    through full turns, a few m/s horizontally and up to ~1 m/s vertically."""
    drive = _drive()
    v = drive.kinematics.vehicle(np.arange(0.0, drive.duration_s, 0.05))
    e = np.rad2deg(v["euler"])
    assert np.abs(e[:, 1]).max() < 60.0
    assert np.abs(e[:, :2]).max(axis=0).min() > 25.0
    assert np.ptp(e[:, 2]) > 360.0
    speed = np.linalg.norm(v["vel_ned"][:, :2], axis=1)
    moving = speed > 1e-9
    # moving for most of the drive, at a walking-to-drone pace most of that time
    assert moving.mean() > 0.7
    assert 0.5 < np.median(speed[moving]) < 4.0
    assert 0.3 < np.abs(v["vel_ned"][:, 2]).max() < 1.2


def test_agile_simulation_excites_every_axis():
    """The ideal unit's increments are the true ones: body rates over 0.5 rad/s about every
    axis and specific force (gravity through the tilt included) over 3 m/s^2 along x and y."""
    res = _sim()
    assert res.drive.duration_s == 300.0 and isinstance(
        res.drive.kinematics, trajectory.AgileKinematics)
    m = res.log.mems
    dt = np.diff(np.concatenate([[0.0], m.time_s]))
    w, f = m.dtheta_rad / dt[:, None], m.dvel_m_s / dt[:, None]
    assert np.all(np.abs(w).max(axis=0) > 0.5)
    assert np.all(np.abs(f[:, :2]).max(axis=0) > 3.0)
    assert np.ptp(f[:, 2]) > 2.0                             # f_z varies too (the z column)
    assert res.log.metadata.extra["stops_s"][0] == [0.0, 60.0]
    assert res.log.metadata.extra["simulation"]["trajectory"] == "agile"


@pytest.mark.parametrize(("kw", "tol_m"), [
    ({}, 0.02),
    ({"mems": StreamTiming(200.0, phase_s=1.3e-3, rate_error_ppm=40.0),
      "mounting_rpy_deg": FLIP, "lever_arm_m": ARM}, 0.1)], ids=["plain", "flipped-lever-arm"])
def test_ideal_unit_navigates_the_agile_path(kw, tol_m):
    """Free-inertial navigation of the ideal unit (memscal.nav.strapdown, with its coning
    and sculling terms) over the 240 s of motion, against the truth: 3 mm (plain; it falls
    with the sample rate: 13 mm at 100 Hz, 0.7 mm at 400 Hz) and 3.4 cm with a 0.95 m lever
    arm (the same at 400 Hz). The car drives allow 1 m over 600 s
    (tests/test_sim_independent.py)."""
    log = with_truth_reference(_sim(**kw))
    for vertical in ("free", "aided"):
        fi = free_inertial(log, None, vertical=vertical)
        assert fi.time_s[-1] - fi.start_s == pytest.approx(240.0, abs=0.01)
        assert fi.max_ds_m < tol_m, (vertical, fi.max_ds_m)


def test_trajectory_field_defaults_to_the_car_and_rejects_unknown_names():
    assert IndependentConfig().trajectory == "car"
    with pytest.raises(ValueError, match="unknown trajectory"):
        simulate_independent(IndependentConfig(trajectory="boat", driving_s=10.0,
                                               stationary_s=10.0))
