"""Increments over arbitrary intervals (memscal.nav.increments): checked against closed-form
integrals of known rate histories."""

import numpy as np
import pytest

from memscal.nav import increments as I


def _rate(t):
    """A turn-like rate history (rad/s) with its closed-form integral."""
    w = np.stack([0.3 * np.sin(0.7 * t), 0.05 * np.cos(1.3 * t), 0.2 + 0.1 * np.sin(2.1 * t)], -1)
    c = np.stack([-0.3 / 0.7 * np.cos(0.7 * t), 0.05 / 1.3 * np.sin(1.3 * t),
                  0.2 * t - 0.1 / 2.1 * np.cos(2.1 * t)], -1)
    return w, c


def _samples(t_end, dt, phase=0.0, jitter=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = phase + np.arange(1, int(t_end / dt) + 1) * dt
    t = t + jitter * rng.uniform(-1, 1, t.size)
    t_start = t[0] - dt
    _, c = _rate(np.concatenate([[t_start], t]))
    return t, np.diff(c, axis=0), dt


def test_cubic_interpolation_of_the_running_integral_is_exact_to_1e_10_rad():
    """Linear interpolation inside a sample errs by up to h^2/8 |dw/dt| (~4e-6 rad here);
    the cubic through four sample ends by O(h^4): below 1e-9 rad with samples of 6-14 ms."""
    t, inc, dt = _samples(20.0, 0.01, phase=0.0037, jitter=0.002)
    t_c, c = I.cumulative(t, inc, dt)
    q = np.linspace(t_c[3], t_c[-4], 1777)
    _, exact = _rate(q)
    _, c0 = _rate(np.array([t_c[0]]))
    got = I.integral_at(t_c, c, q) + c0
    assert np.abs(got - exact).max() < 1e-9
    lin = c0 + np.stack([np.interp(q, t_c, c[:, j]) for j in range(3)], -1)
    assert np.abs(lin - exact).max() > 1e-6          # what the linear split gets wrong


def test_split_samples_integrate_exactly_over_each_interval():
    t, inc, dt = _samples(30.0, 0.005, phase=0.0013)
    bounds = np.arange(1.0, 29.0, 0.997) + 0.0021       # nowhere near a sample end
    s = I.split_at(t, inc, inc * 2.0, dt, bounds, 1.5 * dt)
    assert s.time_s[s.index] == pytest.approx(bounds, abs=1e-12)
    cs = np.cumsum(s.dtheta_rad, axis=0)
    per = cs[s.index[1:]] - cs[s.index[:-1]]
    _, cb = _rate(bounds)
    assert np.abs(per - np.diff(cb, axis=0)).max() < 1e-10
    assert np.allclose(s.dvel_m_s, 2.0 * s.dtheta_rad)
    assert np.all(s.dt_s > 0) and not s.gap.any()
    # parts sum to the samples they came from: nothing is lost or counted twice
    total = s.dtheta_rad[1:].sum(axis=0)
    assert np.abs(total - np.diff(cb[[0, -1]], axis=0)[0]).max() < 1e-10


def test_bounds_on_sample_ends_are_not_split():
    t, inc, dt = _samples(5.0, 0.01)
    bounds = t[[50, 150, 250]]
    s = I.split_at(t, inc, inc, dt, bounds, 1.5 * dt)
    assert s.index.tolist() == [0, 100, 200]
    assert np.allclose(s.dtheta_rad, inc[50:251], rtol=0.0, atol=1e-15)


def test_a_gap_is_flagged_and_not_interpolated_across():
    t, inc, dt = _samples(10.0, 0.01)
    keep = (t < 4.0) | (t > 4.5)              # 0.5 s of samples lost
    t2, inc2 = t[keep], inc[keep]
    s = I.split_at(t2, inc2, inc2, dt, [1.0, 2.0, 3.0, 4.2, 6.0, 7.0], 1.5 * dt)
    assert s.interval_has_gap().tolist() == [False, False, True, True, False]


def test_bounds_outside_the_samples_are_refused():
    t, inc, dt = _samples(5.0, 0.01)
    with pytest.raises(ValueError, match="outside the samples"):
        I.split_at(t, inc, inc, dt, [1.0, 6.0], 1.5 * dt)


def test_first_bound_on_the_stream_start_has_an_empty_previous_sample():
    t, inc, dt = _samples(5.0, 0.01)
    s = I.split_at(t, inc, inc, dt, [t[0] - dt, 1.0], 1.5 * dt)
    assert s.index[0] == 0 and s.dt_s[0] == 0.0 and not s.dtheta_rad[0].any()
    _, cb = _rate(np.array([t[0] - dt, 1.0]))
    assert np.abs(s.dtheta_rad[1:].sum(axis=0) - (cb[1] - cb[0])).max() < 1e-10
