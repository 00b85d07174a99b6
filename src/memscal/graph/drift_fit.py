"""The MEMS drift model by maximum likelihood, for a triad whose prior gives none.

A unit nobody describes gets a default Gauss-Markov drift (memscal.graph.prior: at most
DRIFT_PER_BIAS of its bias sigma, tau 300 s). That guess sets how much of a slow error the
smoother leaves to the drift instead of the constant bias and matrix, so a guess too large
makes every sigma pessimistic and one too small makes them optimistic. Here the data choose:
for the graph linearized at its solution (the drift factors are exactly linear, the rest is
held at that point), the marginal likelihood of the data under drift model theta is

    -2 log p(z | theta) = min_x ||A x - b||^2 + log det(A^T A) + sum_k log det Q_k + const,

A, b the whitened system (A^T A = R^T R after QR elimination) and Q_k the drift's process
covariance per interval, the only noise model theta changes. Per triad (sigma, tau) is
searched on a log grid: a pattern search, steps of 2x then sqrt(2)x, in sigma and along the
valley of constant sigma^2 / tau (VALLEY_MOVES), the one direction the data leave nearly
free: they fix a drift's rate, not how long it stays correlated once that is longer than
they can see. The default stays where the best model beats it by less than
LIKELIHOOD_GAIN_MIN (a likelihood-ratio test): a drift the data cannot see (a gyro drift far
below its white noise over the drive) leaves the surface flat; so does a maximum within the
finest step of a bound of the searched box (``interior``): the likelihood then has no
maximum among the models searched (10-min drives with a 600-s drift put theirs at tau =
the drive's length; such maxima made the sigmas promise too much, NEES 46 and 52 of 24);
and so does a maximum whose tau the data do not bound from below (``tau_bounded_below``):
a drive too short for its drift leaves the valley level toward short tau, where a small
fast drift leaves the whole slow error to the constant bias.
Otherwise tau is the maximum's, and sigma^2 the mean of the profile at that tau (sigma on
the log2 grid of SIGMA_RANGE, weights the likelihood, a flat prior in log sigma): where the
likelihood is sharp that is the maximum; where it only says that the drift is small, not
how small, the larger values the data do not exclude keep their weight.

The EM update of the same model (moments of the smoothed drift plus its posterior) was
tried first and made tau 10-20x short; the likelihood is what EM climbs, evaluated directly.
Cost: one elimination of the whole graph per point (its ordering found once per search),
~15-25 points per triad.

Public names: LIKELIHOOD_GAIN_MIN, SIGMA_RANGE, VALLEY_MOVES, TAU_BOUND_RISE,
neg2_log_likelihood, process_log_det, pattern_search, tau_bounded_below, interior,
profile_sigma.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

#: Improvement of -2 log p over the default drift below which the default stays: the 99 %
#: point of chi2 with 2 degrees of freedom (sigma and tau), a likelihood-ratio test.
LIKELIHOOD_GAIN_MIN = 9.21
#: Searched sigmas, as factors of the default's (log2 bounds).
SIGMA_RANGE = (-6.0, 2.0)
#: The search's unit moves in (log2 sigma factor, log2 tau): sigma at a fixed tau, and tau
#: at a fixed sigma^2 / tau. The data determine a drift's rate sigma^2 / tau (its random-walk
#: intensity over times short against tau) far better than its tau, so the likelihood's
#: valley runs along sigma ~ sqrt(tau); moves along the axes alone climb out of it sideways
#: and stop at its far end (a consumer unit's tau-100-s drift found as 2x sigma at 300 s).
VALLEY_MOVES = ((1.0, 0.0), (-1.0, 0.0), (0.5, 1.0), (-0.5, -1.0))
#: Rise of -2 log p down the valley from the maximum (shorter tau, the same rate) that shows
#: the data exclude faster drifts: chi2 with 1 degree of freedom at 95 %.
TAU_BOUND_RISE = 3.84


def neg2_log_likelihood(gfg: gtsam.GaussianFactorGraph,
                        ordering: gtsam.Ordering | None = None) -> float:
    """min ||A x - b||^2 + log det(A^T A) of a linearized graph (multifrontal QR; ordering:
    COLAMD unless given, as one search re-uses it): -2 log p(z) up to the factors' own
    log det Sigma and constants. Per clique, log |det R| less the log of its noise-model
    sigmas (QR leaves R's diagonal of either sign, so gtsam's logDeterminant is NaN);
    hard (zero-sigma) rows are left out: they do not depend on the drift model."""
    if ordering is None:
        ordering = gtsam.Ordering.ColamdGaussianFactorGraph(gfg)
    bt = gfg.eliminateMultifrontal(ordering, gtsam.EliminateQR)
    chi2 = 2.0 * gfg.error(bt.optimize())
    log_det = 0.0
    seen: set[int] = set()
    for i in range(ordering.size()):
        c = bt[ordering.at(i)].conditional()
        if c.firstFrontalKey() in seen:
            continue
        seen.add(c.firstFrontalKey())
        r = np.abs(np.diag(c.R()))
        model = c.get_model()
        sig = model.sigmas() if model is not None else np.ones(r.size)
        ok = sig > 0.0
        log_det += float(np.sum(np.log(r[ok])) - np.sum(np.log(sig[ok])))
    return chi2 + 2.0 * log_det


def process_log_det(q_sigma: np.ndarray) -> float:
    """sum_k log det Q_k of the drift's process noise (per-interval sigmas (K, n))."""
    return float(2.0 * np.sum(np.log(np.maximum(q_sigma, 1e-300))))


def _in_box(p: tuple[float, float],
            bounds: tuple[tuple[float, float], tuple[float, float]]) -> bool:
    return all(lo <= x <= hi for x, (lo, hi) in zip(p, bounds, strict=True))


def pattern_search(evaluate: Callable[[float, float], float], start: tuple[float, float],
                   bounds: tuple[tuple[float, float], tuple[float, float]],
                   steps=(1.0, 0.5), tol: float = 0.1, moves=VALLEY_MOVES
                   ) -> tuple[tuple[float, float], float, list[dict]]:
    """Minimize evaluate(log2 sigma factor, log2 tau) from ``start`` by the ``moves``
    scaled by each size in ``steps`` (log2 units) within ``bounds``, a move taken where it
    lowers the value by more than ``tol`` (a flat surface ends the search in 1 + 4 per step
    size); returns (point, value, every evaluation as {"log2_sigma", "log2_tau", "value"})."""
    seen: dict[tuple[float, float], float] = {}
    trail: list[dict] = []

    def f(p):
        p = (round(p[0], 6), round(p[1], 6))
        if p not in seen:
            seen[p] = evaluate(*p)
            trail.append({"log2_sigma": p[0], "log2_tau": p[1], "value": seen[p]})
        return seen[p]

    best = (float(start[0]), float(start[1]))
    best_v = f(best)
    for h in steps:
        moved = True
        while moved:
            moved = False
            for d in moves:
                p = (best[0] + h * d[0], best[1] + h * d[1])
                if not _in_box(p, bounds):
                    continue
                v = f(p)
                if v < best_v - tol:
                    best, best_v, moved = p, v, True
    return best, best_v, trail


def tau_bounded_below(evaluate: Callable[[float, float], float], point: tuple[float, float],
                      value: float, bounds: tuple[tuple[float, float], tuple[float, float]],
                      step: float = 0.5, rise: float = TAU_BOUND_RISE) -> bool:
    """Whether -2 log p rises by ``rise`` above the maximum ``point`` (value ``value``)
    along the valley of constant sigma^2 / tau toward shorter tau (moves of -step in log2
    tau, -step/2 in log2 sigma) before the box ends: whether the data exclude drifts faster
    than the maximum's. A short drive leaves the likelihood level down to the shortest tau
    searched, and its maximum then lies anywhere along it (a 10-min drive with a 600-s drift
    put it at 38 s and sigma 1/8 of the default: NEES 173 of 24)."""
    p = point
    while True:
        p = (p[0] - 0.5 * step, p[1] - step)
        if not _in_box(p, bounds):
            return False
        if evaluate(*p) >= value + rise:
            return True


def interior(point: tuple[float, float],
             bounds: tuple[tuple[float, float], tuple[float, float]], step: float) -> bool:
    """Whether ``point`` lies more than ``step`` inside every bound of the box."""
    return all(lo + step < p < hi - step for p, (lo, hi) in zip(point, bounds, strict=True))


def profile_sigma(profile: list[tuple[float, float]]) -> float:
    """log2 sigma factor of sqrt(E[sigma^2]) over profile points (log2 sigma factor,
    -2 log p), weights exp(-(value - min) / 2), a flat prior in log sigma."""
    ls = np.array([p[0] for p in profile])
    v = np.array([p[1] for p in profile])
    w = np.exp(-0.5 * (v - v.min()))
    return float(0.5 * np.log2(np.sum(w * 4.0 ** ls) / np.sum(w)))
