"""The smoother's batched computations against independent ones: the compiled Earth terms
against the numpy algebra they replace, the batched SO(3) logarithm against gtsam's, the
batched reference pose factors against the exact residual they linearize, and a pass made
block by block against the same pass in one block."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from conftest import cached_simulation, with_truth_reference
from memscal.graph import Smoother, SmootherConfig, problem
from memscal.graph import factors as fx
from memscal.graph import smoother as smoother_module
from memscal.nav import earth, transform


def _direct_earth_terms(ref, meta, t, att_err=None):
    """Earth rate and 2 w_ie x v in MEMS axes, at the reference samples, then np.interp."""
    c_bn = transform.quat_to_dcm(ref.quat_bn) @ transform.euler_to_dcm(*meta.mounting_rpy_rad)
    w_ie = earth.earth_rate_ned(ref.lat_rad)
    cor = 2.0 * np.cross(w_ie, ref.vel_ned_m_s)
    if att_err is not None:
        eps = np.stack([np.interp(ref.time_s, att_err.time_s, att_err.eps_n[:, j])
                        for j in range(3)], -1)
        w_ie, cor = w_ie + np.cross(eps, w_ie), cor + np.cross(eps, cor)
    out = []
    for x in (w_ie, cor):
        body = np.einsum("kji,kj->ki", c_bn, x)
        out.append(np.stack([np.interp(t, ref.time_s, body[:, j]) for j in range(3)], -1))
    return out


def test_earth_terms_in_body_match_the_direct_computation():
    log = cached_simulation("ideal", 2, 120.0, stationary_s=30.0).log
    meta = log.metadata
    # inside and beyond the reference's span (held constant there, as np.interp)
    t = np.concatenate([[log.reference.time_s[0] - 1.0], log.mems.time_s[::7],
                        [log.reference.time_s[-1] + 1.0]])
    rng = np.random.default_rng(4)
    kt = np.linspace(log.reference.time_s[0], log.reference.time_s[-1], 50)
    att_err = problem.AttitudeErrors(kt, 1e-3 * rng.standard_normal((50, 3)))
    for err in (None, att_err):
        got = problem.earth_terms_in_body(log.reference, meta, t, err)
        want = _direct_earth_terms(log.reference, meta, t, err)
        for g, w in zip(got, want, strict=True):
            assert np.max(np.abs(g - w)) <= 1e-12 * max(np.max(np.abs(w)), 1e-300)
    # the attitude error does move them (by ~1e-3 of the Earth rate)
    moved = problem.earth_terms_in_body(log.reference, meta, t, att_err)[0] - \
        problem.earth_terms_in_body(log.reference, meta, t)[0]
    assert 1e-9 < np.max(np.abs(moved)) < 1e-6


def test_dcm_to_rotvec_is_gtsams_logmap():
    rng = np.random.default_rng(7)
    axes = rng.standard_normal((400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([10.0 ** rng.uniform(-12, 0, 300), rng.uniform(1.0, 3.1, 100)])
    phi = axes * angles[:, None]
    dcm = np.array([gtsam.Rot3.Expmap(p).matrix() for p in phi])
    got = transform.dcm_to_rotvec(dcm)
    want = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(c)) for c in dcm])
    assert np.max(np.abs(got - want)) < 1e-13
    assert np.max(np.abs(got - phi)) < 1e-12


def _pose(rng, scale_m=6.4e6):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-3, 3, 3)), scale_m * rng.uniform(-1, 1, 3))


@pytest.mark.parametrize("arm_b", [None, np.array([0.4, -0.3, 1.1])])
def test_reference_pose_gm_factors_linearize_the_exact_residual(arm_b):
    """At the linearization point the factor's whitened error is the differenced reference
    error; moved by a small step, it follows the exact residual to second order."""
    rng = np.random.default_rng(11)
    n = 6
    hat_i, hat_j = [_pose(rng) for _ in range(n)], [_pose(rng) for _ in range(n)]
    # the reference: the estimate moved by small errors (rad, m)
    ref_i = [p.retract(np.concatenate([1e-4 * rng.standard_normal(3), rng.standard_normal(3)]))
             for p in hat_i]
    ref_j = [p.retract(np.concatenate([1e-4 * rng.standard_normal(3), rng.standard_normal(3)]))
             for p in hat_j]
    phi_att, phi_pos = rng.uniform(0.5, 1.0, n), rng.uniform(0.5, 1.0, n)
    w_att = np.array([np.linalg.cholesky(np.eye(3) * s) for s in rng.uniform(1e6, 1e8, n)])
    w_pos = np.array([np.linalg.cholesky(np.eye(3) * s) for s in rng.uniform(0.1, 10, n)])
    lin = gtsam.Values()
    for m in range(n):
        lin.insert(fx.X(2 * m), hat_i[m])
        lin.insert(fx.X(2 * m + 1), hat_j[m])

    def arrays(poses):
        return (np.array([p.rotation().matrix() for p in poses]),
                np.array([p.translation() for p in poses]))

    (r_i, p_i), (r_j, p_j) = arrays(hat_i), arrays(hat_j)
    (rot_i, pos_i), (rot_j, pos_j) = arrays(ref_i), arrays(ref_j)
    # the reference position data as they would arrive: moved to the MEMS with the
    # reference attitude over the arm
    if arm_b is not None:
        pos_i, pos_j = pos_i + rot_i @ arm_b, pos_j + rot_j @ arm_b
    factors = fx.reference_pose_gm_factors(list(range(0, 2 * n, 2)), list(range(1, 2 * n, 2)),
                                           r_i, p_i, r_j, p_j, rot_i, pos_i, rot_j, pos_j,
                                           phi_att, phi_pos, w_att, w_pos, lin, arm_b=arm_b)

    def exact(m, x_i, x_j):
        """The whitened differenced residual at poses x_i, x_j, written out directly."""
        def parts(x, rot, pos):
            r = x.rotation().matrix()
            data = pos if arm_b is None else pos + (r - rot) @ arm_b
            return gtsam.Rot3.Logmap(gtsam.Rot3(rot @ r.T)), data - x.translation()
        e_i, d_i = parts(x_i, rot_i[m], pos_i[m])
        e_j, d_j = parts(x_j, rot_j[m], pos_j[m])
        return np.concatenate([w_att[m] @ (e_j - phi_att[m] * e_i),
                               w_pos[m] @ (d_j - phi_pos[m] * d_i)])

    for m, f in enumerate(factors):
        at = gtsam.Values()
        at.insert(fx.X(2 * m), hat_i[m])
        at.insert(fx.X(2 * m + 1), hat_j[m])
        r0 = exact(m, hat_i[m], hat_j[m])
        assert f.error(at) == pytest.approx(0.5 * r0 @ r0, rel=1e-9)
        step = np.concatenate([1e-5 * rng.standard_normal(3), 0.01 * rng.standard_normal(3)])
        moved_i, moved_j = hat_i[m].retract(step), hat_j[m].retract(-0.5 * step)
        at.update(fx.X(2 * m), moved_i)
        at.update(fx.X(2 * m + 1), moved_j)
        r1 = exact(m, moved_i, moved_j)
        lin_err = np.sqrt(2.0 * f.error(at))
        # first order: the change of the residual is matched to within its square
        assert abs(lin_err - np.linalg.norm(r1)) <= 1e-3 * np.linalg.norm(r1 - r0) + 1e-9


def test_a_pass_in_blocks_equals_the_pass_in_one_block(monkeypatch):
    """Per-interval measurements computed block by block equal those of one block, except
    the rates of change at a block's last keyframe (its +-10 ms window ends with the
    block's samples), which agree to the rates' own noise."""
    sim = cached_simulation("gkv10-bench", 1, 150.0, stationary_s=60.0)
    log = with_truth_reference(sim)

    def measure(block, chunk):
        monkeypatch.setattr(smoother_module, "MEASURE_BLOCK", block)
        cal = Smoother(log.metadata, SmootherConfig(chunk_keyframes=chunk))
        cal.add(log.mems, log.reference, log.reference_imu)
        cal._flush_clocks()
        kf = cal._keyframes(final=True)
        ranges = cal._final_ranges(kf.size - 1)
        ends = [min(a + block, hi) for lo, hi in ranges for a in range(lo, hi, block)]
        return cal._measurements(kf, ranges, cal.lin), np.array(ends[:-1])

    (one, _), (blocks, ends) = measure(10**6, 10**6), measure(37, 100)
    n = one["dt"].shape[0]
    assert n > 150 and ends.size > 4 and 100 in ends
    edges = ends - 1                              # intervals ending on a block's edge
    for key in ("phi", "dvel", "dpos", "dt", "w_sub", "a_sub", "dt_sub", "rimu_w", "rimu_a",
                "u_a", "u_g", "m_aa", "m_ag", "m_gg", "theta_raw", "mems_ok", "rimu_ok"):
        a, b = np.asarray(one[key], float), np.asarray(blocks[key], float)
        assert a.shape == b.shape, key
        # sums restarted per block: round-off of the running sums only, which the
        # pseudo-samples' accelerations amplify (position sums divided by h^2, through
        # the Earth-term stand-ins: up to 2e-9 of g)
        assert np.max(np.abs(a - b)) <= 1e-8 * max(np.max(np.abs(a)), 1e-300), key
    for key in ("du_a", "du_g"):
        a, b = one[key], blocks[key]
        inner = np.setdiff1d(np.arange(n), np.concatenate([edges, edges + 1]))
        scale = np.max(np.abs(a))
        assert np.max(np.abs(a[inner] - b[inner])) <= 1e-9 * scale, key
        assert np.max(np.abs(a[edges] - b[edges])) < 0.5 * scale, key


def test_gtsam_gravity_is_normal_gravity_plus_the_centrifugal_term():
    """Written out for the Earth rate along ECEF z: equal to g + w x (w x p) by np.cross,
    for one point and for many."""
    from memscal.graph import factors as fx

    rng = np.random.default_rng(7)
    g, p = rng.normal(size=(5, 3)) * 9.8, rng.normal(size=(5, 3)) * 6.4e6
    want = g + np.cross(fx.OMEGA_IE_E, np.cross(fx.OMEGA_IE_E, p))
    assert np.allclose(fx.gtsam_gravity(g, p), want, rtol=0, atol=1e-12)
    assert np.allclose(fx.gtsam_gravity(g[0], p[0]), want[0], rtol=0, atol=1e-12)
    assert np.abs(fx.gtsam_gravity(g[0], p[0]) - g[0]).max() > 1e-2    # 0.034 m/s^2 at 1 R
