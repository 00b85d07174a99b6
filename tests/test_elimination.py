"""The chunked elimination (memscal.graph.elimination) against gtsam's batch QR solve of
the same linearized graph, and the streaming keep rule on logs whose variables outlive a
chunk (a reference outage, a standstill)."""

import gtsam
import numpy as np
import pytest

from memscal.errors import MemscalError
from memscal.graph import Smoother, SmootherConfig, calibrate
from memscal.graph import elimination as el
from memscal.graph import factors as fx
from memscal.sim.independent import IndependentConfig, simulate_independent


@pytest.fixture(scope="module")
def linear_graph():
    """A 5-min drive's whole graph, linearized at its first pass (reference poses), and
    gtsam's batch multifrontal QR solution with the calibration's marginal sigmas."""
    sim = simulate_independent(IndependentConfig(seed=2, driving_s=300.0, stationary_s=60.0))
    cal = Smoother(sim.log.metadata, SmootherConfig())
    cal.add(sim.log.mems, sim.log.reference, sim.log.reference_imu)
    cal._flush_clocks()
    cal.kf = cal._keyframes(final=True)
    graph, values, _, _ = cal._full_graph(cal.lin)
    lin = graph.linearize(values)
    tree = lin.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(lin),
                                     gtsam.EliminateQR)
    return graph, values, lin, tree.optimize(), tree.marginalCovariance(fx.C_KEY)


@pytest.mark.parametrize("chunk", [1, 7, 100, 100000])
def test_chunked_elimination_gives_the_batch_solution(linear_graph, chunk):
    """Any chunk size (one keyframe, odd, the default, one chunk for all): the calibration
    within 1e-3 of its sigma and its marginal sigmas to 1e-5 (QR on this system, whose
    information spans 1e-2..1e16, leaves ~4e-4 sigma of round-off between orderings), and
    every keyframe variable's solution as the batch's to the same round-off."""
    _, values, lin, batch, cov = linear_graph
    delta, cov_of = el.solve_linear(lin, chunk)
    sigma = np.sqrt(np.diag(cov))
    assert np.max(np.abs(delta.at(fx.C_KEY) - batch.at(fx.C_KEY)) / sigma) < 1e-3
    np.testing.assert_allclose(np.sqrt(np.diag(cov_of(fx.C_KEY))), sigma, rtol=1e-5)
    assert delta.size() == batch.size()
    worst = max(np.max(np.abs(delta.at(k) - batch.at(k))) for k in values.keys())
    assert worst < 1e-2        # m, m/s, rad of a ~1e2 m prior-free position chain


def test_a_factor_on_an_eliminated_variable_is_refused():
    """A keep rule that drops a variable still needed must fail loudly, not lose the later
    factor's information."""
    a, b = gtsam.symbol("x", 0), gtsam.symbol("x", 1)
    unit = gtsam.noiseModel.Unit.Create(1)
    first = gtsam.GaussianFactorGraph()
    first.push_back(gtsam.JacobianFactor(a, np.eye(1), b, -np.eye(1), np.zeros(1), unit))
    first.push_back(gtsam.JacobianFactor(a, np.eye(1), np.ones(1), unit))
    elim = el.ChunkedElimination()
    elim.add(first, keep=lambda k: k == b)
    late = gtsam.GaussianFactorGraph()
    late.push_back(gtsam.JacobianFactor(a, np.eye(1), np.zeros(1), unit))
    with pytest.raises(MemscalError, match="x0"):
        elim.add(late, keep=lambda k: False)
    assert elim.solve().at(b) == pytest.approx([1.0])


def test_kept_variables_have_their_marginals_and_eliminated_ones_none(linear_graph):
    """A keyframe variable carried to the end (``marginal_keys``) has gtsam's batch
    marginal covariance; asking for one that was eliminated is a KeyError, not a number
    that would look like a marginal."""
    _, values, lin, _, _ = linear_graph
    tree = lin.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(lin),
                                     gtsam.EliminateQR)
    n_v = sum(1 for k in values.keys() if gtsam.Symbol(k).chr() == ord("v"))
    probe = fx.V(n_v // 2)
    _, cov_of = el.solve_linear(lin, 100, marginal_keys=[probe])
    exact = tree.marginalCovariance(probe)
    np.testing.assert_allclose(cov_of(probe), exact, rtol=1e-4,
                               atol=1e-4 * np.max(np.diag(exact)))
    with pytest.raises(KeyError):
        cov_of(fx.V(0))


@pytest.mark.parametrize("case", ["outage", "standstill"])
def test_streaming_carries_what_outlives_a_chunk(case):
    """Chunks of 10 keyframes: a 40-s reference outage (the next reference factor is
    differenced from the last keyframe before it, four chunks back) and a 60-s standstill
    (one anchor for six chunks) stream without a variable eliminated too early, and reach
    the whole-graph Levenberg-Marquardt solution within 0.01 sigma (the bound issue 14
    sets; Gauss-Newton stops on a step under 0.1 sigma and LM on its own tolerance, which
    leaves them ~3e-3 sigma apart on the standstill drive, ~1e-4 on the other)."""
    kw = ({"reference_outages": ((150.0, 40.0),), "reference_imu_outages": ((150.0, 40.0),)}
          if case == "outage" else {})
    sim = simulate_independent(IndependentConfig(seed=3, driving_s=240.0, stationary_s=60.0,
                                                 **kw))
    base = SmootherConfig(chunk_keyframes=10, use_standstill=case == "standstill",
                          adapt_reference_errors="never", adapt_drift=False)
    qr = calibrate(sim.log, base)
    if case == "standstill":
        assert qr.report["standstill"]["used"]
    lm = calibrate(sim.log, SmootherConfig(**{**base.__dict__, "final_solver": "lm"}))
    assert np.max(np.abs(qr.calibration - lm.calibration) / lm.sigma) < 0.01
    np.testing.assert_allclose(qr.sigma, lm.sigma, rtol=1e-3)
