"""The reference error model fitted from the residuals (memscal.graph.reference_fit)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from memscal.graph import SmootherConfig, calibrate
from memscal.graph import reference_fit as rf
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import IndependentConfig, ReferenceErrors, simulate_independent


def _ar1(n: int, c: float, tau: float, a: float, rng) -> np.ndarray:
    """n x 3 samples (1 s apart) of a Gauss-Markov part (variance c, tau) plus white (a)."""
    phi = np.exp(-1.0 / tau)
    g = np.zeros((n, 3))
    g[0] = rng.normal(size=3) * np.sqrt(c)
    q = np.sqrt(c * (1 - phi**2))
    for k in range(1, n):
        g[k] = phi * g[k - 1] + q * rng.normal(size=3)
    return g + np.sqrt(a) * rng.normal(size=(n, 3))


@pytest.mark.parametrize("c, tau, a", [(0.0, 1.0, 1.0), (1.0, 60.0, 0.09), (0.5, 20.0, 0.5)])
def test_fit_recovers_white_and_gauss_markov_parts(c, tau, a):
    """Known sequences (no estimate absorbing anything): the white variance within 15 %,
    the Gauss-Markov one within 30 % (it rests on fewer effective samples), tau within a
    factor 1.6; a white sequence gets a Gauss-Markov part below 0.05 of its variance."""
    rng = np.random.default_rng(7)
    n = 20000
    fit = rf.fit_family("pos", _ar1(n, c, tau, a, rng), [(0, n)], 1.0)
    assert fit.white_var == pytest.approx(a, rel=0.15)
    if c == 0.0:
        assert fit.gm_var < 0.05
    else:
        assert fit.gm_var == pytest.approx(c, rel=0.3)
        assert tau / 1.6 < fit.tau_s < tau * 1.6


def test_a_slow_error_largest_mid_run_is_not_fitted_as_zero():
    """A correlated error that a solve left largest in the middle of the run and near zero at
    its ends (a half sine over an hour, plus white noise): a lag product C(l) drops the run's
    ends and exceeds C(0) there; the variogram of differences does not, and the fit keeps a
    correlated part of the right order (its variance 0.5 A^2 over the run)."""
    rng = np.random.default_rng(3)
    n = 3600
    t = np.arange(n)
    x = 3.0 * np.sin(np.pi * t / n)[:, None] + 0.1 * rng.normal(size=(n, 3))
    fit = rf.fit_family("att", x, [(0, n)], 1.0)
    assert fit.gm_var > 0.5
    assert fit.white_var == pytest.approx(0.01, rel=0.3)


def test_damping_and_convergence_of_the_adaptation():
    """A fit of zero halves a scale instead of removing it; a part far below its family's
    total does not hold the loop open, a tau change of a significant part does."""
    assert rf.step(1.0, 0.0) == 0.5
    assert rf.step(0.0, 0.3) == 0.3
    assert rf.step(1.0, 5.0) == rf.MAX_STEP

    def model(gm, white, tau):
        return {f: {"gm_sigma_scale": gm, "white_sigma_scale": white, "tau_s": tau}
                for f in rf.FAMILIES}

    assert rf.changed(model(0.02, 1.0, 300.0), model(0.01, 1.0, 3000.0)) < 0.02
    assert rf.changed(model(1.0, 1.0, 300.0), model(1.0, 1.0, 600.0)) == pytest.approx(0.5)


def test_fit_needs_enough_keyframes():
    x = np.random.default_rng(1).normal(size=(rf.MIN_KEYFRAMES - 1, 3))
    assert rf.fit_family("vel", x, [(0, x.shape[0])], 1.0) is None


def test_posterior_draws_have_the_posterior_covariance():
    """On a graph whose joint posterior gtsam.Marginals computes exactly (priors, a
    between factor and a linear container factor): 3000 draws reproduce its covariance
    to 10 % of the largest entry."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(1, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas([1.0, 2.0])))
    g.add(gtsam.BetweenFactorVector(1, 2, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.5)))
    v = gtsam.Values()
    v.insert(1, np.zeros(2))
    v.insert(2, np.zeros(2))
    jf = gtsam.JacobianFactor(2, np.array([[1.0, 0.3], [0.0, 1.0]]), np.zeros(2),
                              gtsam.noiseModel.Isotropic.Sigma(2, 3.0))
    g.add(gtsam.LinearContainerFactor(jf, v))
    marg = gtsam.Marginals(g, v)
    exact = marg.jointMarginalCovariance([1, 2]).fullMatrix()
    # one keyframe per chunk: each draw is solved across two chunks of the elimination
    draws = rf.posterior_samples(g, v, marg.marginalCovariance, 3000,
                                 np.random.default_rng(0), chunk_keyframes=1)
    x = np.array([np.concatenate([d.at(1), d.at(2)]) for d in draws])
    assert np.max(np.abs(np.cov(x.T) - exact)) < 0.1 * np.max(np.abs(exact))


@pytest.fixture(scope="module")
def misreported():
    """No reference IMU, reference errors 3x the sigmas it reports (Gauss-Markov with the
    assumed taus), 900 s of driving."""
    sim = simulate_independent(IndependentConfig(
        seed=4, driving_s=900.0, stationary_s=120.0, reference_imu=None,
        reference_errors=ReferenceErrors.gauss_markov(sigma_scale=3.0,
                                                      reported_scale=1.0 / 3.0)))
    return sim


@pytest.mark.slow   # ~60 s: three adaptation rounds of a 30-min drive
def test_misreported_sigmas_are_adapted(misreported):
    """Held at the assumed model the fit fails (reference chi2/dim ~9); adapted ("auto"
    sees the contradiction), the Gauss-Markov scales come out near 3 (the velocity family,
    which the inertial data see best, within [2, 4.5]), no family is above the warn limit,
    and the coefficients stay within 3 sigma of the truth."""
    held = calibrate(misreported.log, SmootherConfig(adapt_reference_errors=False))
    assert held.report["quality"]["verdict"] == "fail"
    assert held.report["reference_model"]["adapted"] is False
    res = calibrate(misreported.log, SmootherConfig())
    rm = res.report["reference_model"]
    assert rm["adapted"] is True and "chi2/dim" in rm["why"]
    assert rm["used"]["vel"]["gm_sigma_scale"] == pytest.approx(3.0, rel=0.5)
    assert res.report["quality"]["verdict"] in ("pass", "warn")
    assert max(res.report["quality"]["chi2_per_dim"][f]
               for f in ("reference_pose", "reference_velocity")) < 1.5
    assert any("adapted" in r for r in res.report["quality"]["reasons"])
    cmp = compare_with_truth(res, misreported.truth)
    assert cmp["within_3_sigma"] >= 23


def test_assumed_model_that_fits_is_kept(misreported):
    """'auto' leaves a log alone whose reference errors are what the model assumes (the
    default simulation): no adaptation rounds, the default factors."""
    sim = simulate_independent(IndependentConfig(seed=4, driving_s=600.0, stationary_s=60.0))
    res = calibrate(sim.log, SmootherConfig())
    rm = res.report["reference_model"]
    assert rm["adapted"] is False and rm["rounds"] == []
    assert rm["used"] == rm["assumed"]


def test_result_change_between_rounds():
    """The settling test of the adaptation: the shift of an estimate in its (new) sigmas and
    the relative change of a sigma, each the largest over the elements."""
    from memscal.graph.smoother import _result_change

    before = (np.array([1.0, 2.0]), np.array([0.5, 1.0]))
    after = (np.array([1.1, 2.0]), np.array([0.5, 1.2]))
    shift, change = _result_change(before, after)
    assert shift == pytest.approx(0.2)
    assert change == pytest.approx(0.2)
