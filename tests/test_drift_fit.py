"""The drift model by maximum likelihood (memscal.graph.drift_fit): the likelihood against a
dense computation, the search, the choice, and the smoother's use of them."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from memscal.graph import SmootherConfig, calibrate
from memscal.graph import drift_fit as df
from memscal.sim.independent import IndependentConfig, simulate_independent


def test_the_likelihood_equals_the_dense_formula():
    """chi2 at the optimum + log det(A^T A) of a small linear system, some factors with
    non-unit sigmas, against numpy on the whitened dense matrix."""
    rng = np.random.default_rng(3)
    dims = {0: 3, 1: 2, 2: 4}
    gfg = gtsam.GaussianFactorGraph()
    rows = []
    for keys in ((0,), (0, 1), (1, 2), (2,), (0, 2), (1,)):
        m = int(rng.integers(2, 5))
        blocks = {k: rng.normal(size=(m, dims[k])) for k in keys}
        b = rng.normal(size=m)
        sig = rng.uniform(0.1, 3.0, size=m)
        model = gtsam.noiseModel.Diagonal.Sigmas(sig)
        if len(keys) == 1:
            f = gtsam.JacobianFactor(keys[0], blocks[keys[0]], b, model)
        else:
            f = gtsam.JacobianFactor(keys[0], blocks[keys[0]], keys[1], blocks[keys[1]], b,
                                     model)
        gfg.push_back(f)
        a = np.zeros((m, sum(dims.values())))
        off = {0: 0, 1: 3, 2: 5}
        for k, blk in blocks.items():
            a[:, off[k]:off[k] + dims[k]] = blk
        rows.append((a / sig[:, None], b / sig))
    a = np.vstack([r[0] for r in rows])
    b = np.concatenate([r[1] for r in rows])
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    dense = float(np.sum((a @ x - b) ** 2) + np.linalg.slogdet(a.T @ a)[1])
    assert df.neg2_log_likelihood(gfg) == pytest.approx(dense, abs=1e-8)


def test_the_search_finds_a_bowl_and_stops_on_a_flat_surface():
    calls = []

    def bowl(s, t):
        calls.append((s, t))
        return 10.0 * (s - 0.5 * t + 6.0) ** 2 + 0.5 * (t - 9.0) ** 2

    point, value, trail = df.pattern_search(bowl, (0.0, 8.0), ((-6.0, 2.0), (3.0, 12.0)))
    assert point == (-1.5, 9.0) and value == 0.0
    assert len(trail) == len(set(calls))                 # every point evaluated once
    _, _, flat = df.pattern_search(lambda s, t: 1e-3 * s, (0.0, 8.0), ((-6.0, 2.0),
                                                                        (3.0, 12.0)))
    assert len(flat) == 9                # the start and four neighbours per step size


def test_the_search_follows_a_valley_of_constant_rate_that_axis_steps_leave():
    """-2 log p of a drift is a long valley along sigma^2 / tau fixed (sigma ~ sqrt(tau)):
    the search walks along it to the maximum, where sigma and tau steps alone stop at
    short of it (each climbs the valley's steep side)."""
    def valley(s, t):
        return 40.0 * (s - 0.5 * t + 6.0) ** 2 + 0.3 * (t - 11.0) ** 2

    box = ((-6.0, 2.0), (3.0, 12.0))
    point, value, _ = df.pattern_search(valley, (0.0, 8.0), box)
    assert point == (-0.5, 11.0) and value == 0.0
    axes = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    stuck, _, _ = df.pattern_search(valley, (0.0, 8.0), box, moves=axes)
    assert stuck[1] < 11.0 and valley(*stuck) >= 0.3      # stopped short of the maximum


def test_tau_is_bounded_below_only_where_faster_drifts_are_excluded():
    """Down the valley from the maximum, -2 log p must rise by TAU_BOUND_RISE before the
    box ends: a valley level toward short tau (a drive too short for its drift) is not."""
    box = ((-6.0, 2.0), (3.0, 12.0))

    def bounded(s, t):
        return 40.0 * (s - 0.5 * t + 6.0) ** 2 + (2.0 * (9.0 - t) ** 2 if t < 9.0 else 0.0)

    def level(s, t):
        return 40.0 * (s - 0.5 * t + 6.0) ** 2 + (0.5 if t < 9.0 else 0.0)

    for top in (9.0, 11.0):
        assert df.tau_bounded_below(bounded, (0.5 * top - 6.0, top), 0.0, box)
        assert not df.tau_bounded_below(level, (0.5 * top - 6.0, top), 0.0, box)


def test_a_maximum_on_the_edge_of_the_box_is_not_interior():
    box = ((-6.0, 2.0), (3.3, 11.8))
    assert df.interior((-1.0, 8.2), box, 0.5)
    assert not df.interior((-5.5, 8.2), box, 0.5)       # the sigma floor
    assert not df.interior((-1.0, 3.7), box, 0.5)       # the shortest tau
    assert not df.interior((1.5, 8.2), box, 0.5)


def test_the_profile_mean_is_the_maximum_where_sharp_and_keeps_larger_values_where_flat():
    grid = np.arange(-6.0, 2.5)
    sharp = [(g, 400.0 * (g + 2.0) ** 2) for g in grid]
    assert df.profile_sigma(sharp) == pytest.approx(-2.0, abs=1e-6)
    # flat below -2 (the data bound the drift from above only): larger than -2 keeps weight
    flat = [(g, 0.0 if g <= -2.0 else 3.0 * (g + 2.0)) for g in grid]
    got = df.profile_sigma(flat)
    assert got > df.profile_sigma([p for p in flat if p[0] <= -2.0]) + 0.2
    w = np.array([np.exp(-0.5 * v) for _, v in flat])
    assert got == pytest.approx(0.5 * np.log2(np.sum(w * 4.0 ** grid) / np.sum(w)))


@pytest.mark.slow   # ~1 min on 2 busy cores
def test_drift_model_from_the_log_when_the_prior_has_none():
    """A factory document without a drift model (the unit's in-run drift is 0.02 deg/h and
    0.02 mg, tau 600 s; the default guess 0.04 deg/h and 0.05 mg, tau 300 s): the
    accelerometer drift the data see is moved toward the truth's low-frequency power
    (sigma^2 tau below the default's), the gyro drift they cannot see keeps the default;
    a document with a drift model is not searched."""
    sim = simulate_independent(IndependentConfig(seed=2, driving_s=900.0, stationary_s=120.0,
                                                 factory_noise=False))
    res = calibrate(sim.log, SmootherConfig(adapt_drift=True))
    dm = res.report["drift_model"]
    acc, gyr = dm["search"]
    assert acc["triad"] == "accel" and acc["used"]
    assert acc["likelihood_gain"] >= df.LIKELIHOOD_GAIN_MIN
    a0, a1 = dm["assumed"], dm["used"]
    power0 = a0["accel_sigma_m_s2"][0] ** 2 * a0["accel_tau_s"][0]
    power1 = a1["accel_sigma_m_s2"][0] ** 2 * a1["accel_tau_s"][0]
    assert power1 < 0.75 * power0
    assert a1["accel_sigma_m_s2"][0] == pytest.approx(acc["sigma_factor"]
                                                      * a0["accel_sigma_m_s2"][0])
    assert not gyr["used"] and dm["used"]["gyro_sigma_rad_s"] == dm["assumed"]["gyro_sigma_rad_s"]
    said = [r for r in res.report["quality"]["reasons"] if "MEMS drift model fitted" in r]
    assert len(said) == 1 and "accelerometers" in said[0] and "gyros" not in said[0]
    kept = calibrate(simulate_independent(IndependentConfig(
        seed=2, driving_s=300.0, stationary_s=60.0)).log, SmootherConfig(adapt_drift=True))
    assert kept.report["drift_model"]["adapted"] is False
    assert kept.report["drift_model"]["search"] == []


def test_the_option_reaches_the_smoother_from_the_cli_and_a_job():
    """--fit-drift / --no-fit-drift become the job option adapt_drift, a bool the service
    checks, and the SmootherConfig field both paths build (on unless said)."""
    import argparse

    from memscal.cli.tuning_options import add_tuning_options, tuning_options
    from memscal.graph.config import tuning_fields
    from memscal.service.api import RequestError
    from memscal.service.queries import check_options
    from memscal.service.worker import smoother_config

    p = argparse.ArgumentParser()
    add_tuning_options(p)
    opts = tuning_options(p.parse_args(["--no-fit-drift"]))
    assert opts == {"adapt_drift": False}
    assert tuning_fields(opts) == {"adapt_drift": False}
    assert smoother_config(check_options(opts)).adapt_drift is False
    assert tuning_options(p.parse_args(["--fit-drift"])) == {"adapt_drift": True}
    assert tuning_options(p.parse_args([])) == {}
    assert smoother_config(check_options({})).adapt_drift is True
    with pytest.raises(RequestError, match="adapt_drift"):
        check_options({"adapt_drift": "yes"})
