"""The IMU factors' numerics against independent computations: the pseudo-samples that feed
gtsam reproduce the deltas and (nearly) their bias Jacobians, the Earth terms that gtsam
applies are compensated exactly, and a matrix error of the data maps onto the effective
biases as the data themselves say. Each is checked against a direct integration of the
samples (memscal.graph._kernels.interval_subdeltas, itself checked against closed-form
trajectories in tests/test_strapdown_closed_form.py)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from conftest import ideal_keyframe_measurements
from memscal.graph import factors as fx
from memscal.graph._kernels import interval_subdeltas
from memscal.graph.smoother import _matrix_maps

RATE_HZ = 200.0
N = 200                                  # one 1-s interval
DT = np.full(N + 1, 1.0 / RATE_HZ)
T = np.arange(N + 1) / RATE_HZ
IDX = np.array([0, N])
#: a car turning out of a bend while accelerating: rate and specific force change within
#: the interval (what a constant effective bias does not follow by itself)
RATE = np.stack([0.02 + 0.1 * np.sin(3 * T), 0.01 * T, -0.125 + 0.05 * T], -1)
FORCE = np.stack([1.7 + 0.5 * np.cos(2 * T), 2.6 + 0 * T, 9.64 + 0 * T], -1)
DTH, DV = RATE / RATE_HZ, FORCE / RATE_HZ


def _deltas(dth, dv):
    """(rotation vector, position, velocity) of the interval, directly integrated."""
    th, v, p, _ = interval_subdeltas(dth, dv, DT, IDX, 1)
    return np.concatenate([th[0, -1], p[0, -1], v[0, -1]])


def _pim(n_sub: int, omega_coriolis=None, state_parts=None):
    th, v, p, dts = interval_subdeltas(DTH, DV, DT, IDX, n_sub)
    if state_parts is not None:
        th, v, p = fx.coriolis_precompensated(th, v, p, dts, *state_parts)
    om, acc, dt = fx.pseudo_samples(th, v, p, dts)
    params = gtsam.PreintegrationParams(np.zeros(3) if state_parts is None
                                        else fx.gtsam_gravity(state_parts[3][0],
                                                              state_parts[1][0]))
    if omega_coriolis is not None:
        params.setOmegaCoriolis(omega_coriolis)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for i in range(dt.shape[1]):
        pim.integrateMeasurement(acc[0, i], om[0, i], dt[0, i])
    return pim


def _predicted(pim, bias=None, state=None):
    st = pim.predict(state or gtsam.NavState(), bias or gtsam.imuBias.ConstantBias())
    return np.concatenate([gtsam.Rot3.Logmap(st.attitude()), st.position(), st.velocity()])


def test_pseudo_samples_reproduce_the_deltas_and_nearly_their_bias_jacobians():
    """Exact deltas at any sub-block count. gtsam's Jacobians are its Euler sums over the
    pseudo-samples: the rotation's per gyro bias is second order (1e-5 relative at 40
    sub-blocks), the velocity's per gyro bias first order, 1 / (2 n) of itself: the reason
    SmootherConfig.imu_substeps is 40 (measured)."""
    exact = _deltas(DTH, DV)
    bg = np.array([1e-4, -5e-5, 2e-5])
    true = _deltas(DTH - bg / RATE_HZ, DV) - exact
    for n_sub in (10, 40):
        pim = _pim(n_sub)
        assert np.abs(_predicted(pim) - exact).max() < 1e-12
        got = _predicted(pim, gtsam.imuBias.ConstantBias(np.zeros(3), bg)) - _predicted(pim)
        rel = [np.linalg.norm(got[s] - true[s]) / np.linalg.norm(true[s])
               for s in (slice(0, 3), slice(6, 9))]
        assert rel[0] < 2e-3 / n_sub, rel
        assert rel[1] == pytest.approx(1.0 / (2 * n_sub), rel=0.1), rel


def test_a_matrix_error_of_the_data_maps_onto_the_effective_biases():
    """(I + K^) B = m vec(dK): the biases from the maps move the integrated rotation and
    velocity as the matrix error of the data does, to 1e-4 of the effect, also where rate
    and force change within the interval (the interval's mean would be 2-5 % off here)."""
    class Lin:
        ka = np.zeros((3, 3))
        kg = np.zeros((3, 3))

    maps = _matrix_maps(DTH, DV, DT, IDX, Lin)
    exact = _deltas(DTH, DV)
    dk = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.3], [-0.5, 0.0, 0.0]])
    eps = 1e-6
    for triad in ("gyro", "accel"):
        if triad == "gyro":
            moved = _deltas(DTH + eps * DTH @ dk.T, DV)
            bg, ba = maps["m_gg"][0] @ dk.ravel(), maps["m_ag"][0] @ dk.ravel()
        else:
            moved = _deltas(DTH, DV + eps * DV @ dk.T)
            bg, ba = np.zeros(3), maps["m_aa"][0] @ dk.ravel()
        as_bias = _deltas(DTH + eps * bg / RATE_HZ, DV + eps * ba / RATE_HZ)
        for s in (slice(0, 3), slice(6, 9)):
            effect = (moved - exact)[s]
            assert np.linalg.norm((as_bias - moved)[s]) < 1e-4 * np.linalg.norm(effect) + 1e-12


def test_the_earth_terms_gtsam_applies_are_compensated_exactly():
    """With omegaCoriolis set, gtsam's prediction from the compensated deltas at the
    state the data were prepared with equals the direct prediction without Earth terms
    (1e-9 rad, 1e-7 m/s: gtsam's own formula is 1e-4 m/s off the documented one), and away
    from that state it moves with the Earth rate's direction: the attitude turned by 0.01
    rad changes the predicted rotation by the turned Earth rate (omega_ie x dtheta) dt, to
    2 %."""
    rot = gtsam.Rot3.Ypr(0.3, 0.1, -0.2).matrix()
    pos = np.array([2.8e6, 1.6e6, 5.5e6])
    vel = np.array([10.0, -5.0, 1.0])
    grav = -9.8 * pos / np.linalg.norm(pos)
    parts = (rot[None], pos[None], vel[None], grav[None])
    comp = _pim(40, fx.OMEGA_IE_E, parts)
    state = gtsam.NavState(gtsam.Rot3(rot), pos, vel)
    params = gtsam.PreintegrationParams(grav)
    direct = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    th, v, p, dts = interval_subdeltas(DTH, DV, DT, IDX, 40)
    om, acc, dt = fx.pseudo_samples(th, v, p, dts)
    for i in range(dt.shape[1]):
        direct.integrateMeasurement(acc[0, i], om[0, i], dt[0, i])
    a, b = comp.predict(state, gtsam.imuBias.ConstantBias()), \
        direct.predict(state, gtsam.imuBias.ConstantBias())
    assert np.abs(gtsam.Rot3.Logmap(a.attitude().between(b.attitude()))).max() < 1e-9
    assert np.abs(a.velocity() - b.velocity()).max() < 1e-7
    assert np.abs(a.position() - b.position()).max() < 1e-7
    d = np.array([0.01, 0.0, 0.0])
    turned = gtsam.NavState(gtsam.Rot3(rot @ gtsam.Rot3.Expmap(d).matrix()), pos, vel)
    a2 = comp.predict(turned, gtsam.imuBias.ConstantBias())
    rel0 = rot.T @ a.attitude().matrix()
    rel1 = (rot @ gtsam.Rot3.Expmap(d).matrix()).T @ a2.attitude().matrix()
    # R_i^T R_j = Exp(-R_i^T w T) dR: the Earth rate in the turned axes, (d x w_b) T more
    change = gtsam.Rot3.Logmap(gtsam.Rot3(rel1 @ rel0.T))
    want = np.cross(d, rot.T @ fx.OMEGA_IE_E) * comp.deltaTij()
    assert np.linalg.norm(change - want) < 0.02 * np.linalg.norm(want), (change, want)
    # the velocity turns with the attitude only through the body-axes deltas (the data and
    # the Coriolis share the data carry, 2 w_b x v T): the centrifugal term stays in the
    # navigation frame (it is in gtsam's gravity). Carried in the deltas, it turned with the
    # attitude (1.7e-4 m/s here, 0.017 m/s^2 * 0.01 rad) and pinned it; 1e-5 m/s remain from
    # gtsam's own Earth-rate terms.
    t = comp.deltaTij()
    body = v[0, -1] + 2.0 * rot.T @ np.cross(fx.OMEGA_IE_E, vel) * t
    moved = a2.velocity() - a.velocity()
    expected = (rot @ gtsam.Rot3.Expmap(d).matrix() - rot) @ body
    centrifugal = np.linalg.norm(np.cross(fx.OMEGA_IE_E, np.cross(fx.OMEGA_IE_E, pos)))
    assert np.linalg.norm(moved - expected) < 0.25 * centrifugal * 0.01 * t


def test_the_imu_factor_predicts_the_true_next_keyframe():
    """End to end on an ideal IMU with the true reference: the factors' pseudo-samples
    (Earth terms compensated for gtsam's omegaCoriolis) predict every next keyframe from
    the true one to 1e-7 rad and 1e-5 m/s."""
    m, n = ideal_keyframe_measurements(300.0, 60.0)
    ref = m["ref"]
    rot, vel = [], []
    for k in range(n):
        pim = fx.imu_factor(k, m["w_sub"][k], m["a_sub"][k], m["dt_sub"][k],
                            fx.gtsam_gravity(ref.gravity_e[k], ref.pos_e[k]), 1e-6, 1e-5,
                            1e-8).preintegratedMeasurements()
        st = pim.predict(gtsam.NavState(gtsam.Rot3(ref.rot_be[k]), ref.pos_e[k],
                                        ref.vel_e[k]), gtsam.imuBias.ConstantBias())
        rot.append(gtsam.Rot3.Logmap(gtsam.Rot3(st.attitude().matrix().T
                                                @ ref.rot_be[k + 1])))
        vel.append(st.velocity() - ref.vel_e[k + 1])
    assert np.abs(rot).max() < 1e-7
    assert np.abs(np.mean(vel, axis=0)).max() < 1e-7
    assert np.abs(vel).max() < 1e-5
