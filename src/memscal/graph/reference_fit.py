"""The reference's error model from the smoother's own residuals (variance components).

A reference INS/GNSS log reports sigmas (or none) and says nothing about how its errors
correlate in time; the smoother's factors assume a first-order Gauss-Markov process per
family plus a small white floor (memscal.reference_model). This module fits, per family
(attitude, position, velocity), the model

    e_k = g_k + w_k,   g Gauss-Markov (variance c * S_k, correlation time tau),
                       w white (variance a * S_k),

to the estimated reference errors e_k = reference - estimate at the keyframes, S_k the
reported (or default) covariance, normalized per axis so that c and a are squared scale
factors of the reported sigmas. The pooled variogram of the normalized errors, D(l) =
E[(e_k+l - e_k)^2] / 2 over lags l (within runs of consecutive reference keyframes; outages
break them), is a + c (1 - exp(-l dt / tau)), fitted over a grid of tau (a, c >= 0 by least
squares with relative weights per tau).

The smoother's factors take the fit in one of two forms (``to_config``):
- **white** where the correlated part adds less long-run variance than the white one
  (c (1 + phi) / (1 - phi) <= a, phi = exp(-dt / tau)): an absolute factor per keyframe
  of variance a + c (1 + phi) / (1 - phi) (the correlated part counted with its long-run
  weight, so averages over many keyframes are not over-trusted);
- **gauss_markov** otherwise: the differenced factors with (c, tau), the white part a as
  their floor. The floor's correlation between consecutive differences is ignored, which
  makes the white part's long-run information pessimistic, never optimistic.

The residuals of a smoother are smaller than the errors by what the estimate absorbs
(their redundancy); for the reference families of a calibration drive the MEMS and
reference IMU determine the short-term motion far better than the reference's errors, so
the redundancy is close to one except for slow errors that the inertial data cannot tell
from motion. The fit is iterated with the solve (``Smoother.finish``) until its scales and
correlation times change by less than ``ADAPT_TOLERANCE``.

Public names: ADAPT_TOLERANCE, ADAPT_ABOVE_CHI2_PER_DIM, MIN_KEYFRAMES, FAMILIES, FamilyFit,
fit_family, fit_all, draw_posterior, posterior_samples,
reference_errors, to_config, model_of, changed, describe, step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from itertools import pairwise

import gtsam
import numpy as np

from memscal.graph import factors as fx
from memscal.graph.elimination import chunk_plan, solve_linear
from memscal.reference_model import FAMILIES

#: "auto" adapts when a reference family's chi2/dim exceeds this (or is below memscal.quality's
#: pessimistic limit). Under a true model a family sits at or below 1 (the states absorb part
#: of it) and its chi2/dim scatters by sqrt(2/dim), 0.014 for an hour of 1-s keyframes; 1.2
#: leaves room for the model's approximations. The verdict's warning stays at 1.5: a fit
#: between the two is adapted, not distrusted (reference errors 2x their assumed sigma and
#: tau gave 1.4 and NEES 42 unadapted).
ADAPT_ABOVE_CHI2_PER_DIM = 1.2
#: Relative change of every scale and tau below which the adaptation has converged.
ADAPT_TOLERANCE = 0.15
#: A family is adapted only with at least this many reference keyframes.
MIN_KEYFRAMES = 300
#: Lags (keyframes) of the autocovariance fit. Longer lags are left out: there the
#: estimate's own error (the inertial data's drift, shaped by the model the solve assumed)
#: adds to the reference's, and a fit would return the assumed model to itself. The slope
#: at short lags, which the differenced factors need (innovation c (1 - phi^2) and the white
#: part), is what these lags determine.
_LAGS = np.array([1, 2, 3, 4, 6, 8, 11, 16, 22, 32, 45, 64, 90, 128, 180, 256, 360, 512])
#: Correlation times tried, in keyframe spacings: a shorter one cannot be told from white
#: noise at the keyframes (its variogram is flat from the first lag), so it is white here.
_TAUS_DT = np.geomspace(2.0, 5000.0, 70)



@dataclass
class FamilyFit:
    """One family's fitted error model: squared scales of the reported sigmas."""

    family: str
    keyframes: int
    white_var: float          # a
    gm_var: float             # c
    tau_s: float


def _variogram(n: np.ndarray, runs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Pooled variogram D(l) = E[(n_k+l - n_k)^2] / 2 for the lags that fit in the runs
    (rows of n, all axes pooled), and those lags. Estimated from the differences, not as
    C(0) - C(l): the two sample moments cover different samples (C(l) drops each run's last
    l), and where a slow error is larger in a run's middle than at its ends their difference
    went negative (a fit of zero for a reference five times worse than it reported)."""
    lags = _LAGS[_LAGS < max((b - a for a, b in runs), default=0) // 4]
    d = np.empty(lags.size)
    for i, lag in enumerate(lags):
        num, cnt = 0.0, 0
        for a, b in runs:
            if b - a > lag:
                num += float(np.sum((n[a + lag:b] - n[a:b - lag]) ** 2))
                cnt += (b - a - lag) * n.shape[1]
        d[i] = 0.5 * num / max(cnt, 1)
    return d, lags


def fit_family(family: str, normalized: np.ndarray, runs: list[tuple[int, int]],
               dt_s: float, draws: list[np.ndarray] = ()) -> FamilyFit | None:
    """Fit (a, c, tau) to normalized residuals (K, 3) over runs of consecutive keyframes
    [a, b) spaced dt_s; their autocovariance plus the mean of the posterior draws' (K, 3)
    (the part of the errors the estimate absorbed); None with fewer than MIN_KEYFRAMES."""
    if sum(b - a for a, b in runs) < MIN_KEYFRAMES:
        return None
    d, lags = _variogram(normalized, runs)
    if draws:
        d = d + np.mean([_variogram(x, runs)[0] for x in draws], axis=0)
    if lags.size < 3:
        return None
    # the variogram D(l) = a + c (1 - exp(-l dt / tau)), fitted with relative weights: its
    # short lags, which fix the white part and the innovation, are the precise ones
    w = 1.0 / np.maximum(d, 1e-9 * float(np.max(d)) + 1e-300)
    best = None
    for tau in _TAUS_DT * dt_s:
        g = 1.0 - np.exp(-lags * dt_s / tau)
        basis = np.stack([np.ones_like(g), g], axis=1) * w[:, None]
        (a, c), *_ = np.linalg.lstsq(basis, d * w, rcond=None)
        if a < 0.0 or c < 0.0:           # one part alone, the other at zero
            a, c = max(float((d * w) @ w / (w @ w)), 0.0), 0.0
            alt_c = max(float((d * w) @ (g * w) / ((g * w) @ (g * w))), 0.0)
            if np.sum((d * w - alt_c * g * w) ** 2) < np.sum((d * w - a * w) ** 2):
                a, c = 0.0, alt_c
        sse = float(np.sum((d * w - a * w - c * g * w) ** 2))
        if best is None or sse < best[0]:
            best = (sse, float(a), float(c), float(tau))
    _, a, c, tau = best
    return FamilyFit(family, int(sum(b - a for a, b in runs)), a, c, tau)


def _runs(on_ref: np.ndarray, times: np.ndarray, dt_s: float) -> list[tuple[int, int]]:
    """Runs [a, b) of keyframes (indices into the on-reference subset) spaced dt_s."""
    t = times[on_ref]
    if t.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(t) > 1.5 * dt_s) + 1
    edges = np.concatenate([[0], breaks, [t.size]])
    return [(int(a), int(b)) for a, b in pairwise(edges) if b > a]


def reference_errors(est: gtsam.Values, m: dict) -> dict[str, np.ndarray]:
    """Per family, the reference minus the estimate at the keyframes on the reference,
    in NED axes and divided by the reported (or default) sigma per axis: (K_ref, 3)."""
    refk = m["ref"]
    ks = np.flatnonzero(m["on_ref"])
    att, pos, vel = (np.zeros((ks.size, 3)) for _ in range(3))
    for i, k in enumerate(ks):
        pose = est.atPose3(fx.X(int(k)))
        att[i] = gtsam.Rot3.Logmap(gtsam.Rot3(refk.rot_be[k] @ pose.rotation().matrix().T))
        pos[i] = refk.pos_e[k] - pose.translation()
        vel[i] = refk.vel_e[k] - est.atVector(fx.V(int(k)))
    return _normalized(refk, ks, {"att": att, "pos": pos, "vel": vel})


#: Posterior samples per adaptation round (each one a solve of the linearized graph).
POSTERIOR_SAMPLES = 2


#: Information added to every variable, as a fraction of its marginal information (the
#: latest variable of each kind, X, V, B, C, ..., asked of the solver), to carry a draw's linear
#: term (see posterior_samples): small enough to leave the posterior as it is, large
#: enough that the term's right-hand side g / sqrt(eta) keeps the QR solve accurate (an
#: absolute 1e-8 lost the precision of the well-determined variables).
_ETA_FRACTION = 1e-4


def posterior_samples(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values, cov_of,
                      n: int, rng: np.random.Generator, chunk_keyframes: int
                      ) -> list[gtsam.VectorValues]:
    """n draws of x - x^ from the Gaussian posterior of the graph linearized at est (its
    optimum): delta = (A^T A)^-1 g with g = A^T eps, eps ~ N(0, I) per whitened row (none
    on a constrained factor's hard rows; Hessian factors, the linearized IMU factors: a
    square root of their information), so Cov(delta) = (A^T A)^-1.
    The linear term g enters as one factor per variable, ||sqrt(eta) d - g / sqrt(eta)||^2
    (eta 1e-4 of the marginal information of the latest variable of its kind, cov_of(key):
    the solve keeps those marginals), and the linear graph is solved as the smoother
    solves it (memscal.graph.elimination: QR, chunk by chunk; Cholesky meets
    indeterminate systems here)."""
    gfg = graph.linearize(est)
    keys = list(est.keys())
    zero = est.zeroVectors()
    dims = {k: zero.at(k).size for k in keys}
    by_kind: dict[str, list[int]] = {}
    for k in keys:
        by_kind.setdefault(gtsam.Symbol(k).chr(), []).append(k)
    scale = {}
    for ks in by_kind.values():
        var = np.diag(cov_of(max(ks)))
        for k in ks:
            scale[k] = var
    out = []
    plan = None
    for _ in range(n):
        grad = est.zeroVectors()
        extra: dict[int, np.ndarray] = {}
        for i in range(gfg.size()):
            f = gfg.at(i)
            if isinstance(f, gtsam.JacobianFactor):
                eps = rng.normal(size=f.rows())
                if f.isConstrained():       # hard rows (sigma 0) take no noise
                    eps[f.get_model().sigmas() == 0.0] = 0.0
                f.transposeMultiplyAdd(1.0, eps, grad)
                continue
            w, v = np.linalg.eigh(f.information())
            z = v @ (np.sqrt(np.clip(w, 0.0, None)) * rng.normal(size=w.size))
            o = 0
            for key in f.keys():
                extra[key] = extra.get(key, 0.0) + z[o:o + dims[key]]
                o += dims[key]
        g2 = gtsam.GaussianFactorGraph()
        g2.push_back(gfg)
        for key in keys:
            se = np.sqrt(_ETA_FRACTION / np.maximum(scale[key], 1e-300))
            lin = grad.at(key) + extra.get(key, 0.0)
            g2.push_back(gtsam.JacobianFactor(key, np.diag(se), lin / se,
                                              gtsam.noiseModel.Unit.Create(dims[key])))
        if plan is None:        # every draw's graph has the same structure
            plan = chunk_plan((g2.at(i).keys() for i in range(g2.size())), chunk_keyframes)
        out.append(solve_linear(g2, chunk_keyframes, plan)[0])
    return out


def _sample_errors(sample: gtsam.VectorValues, est: gtsam.Values, m: dict
                   ) -> dict[str, np.ndarray]:
    """A posterior draw of the keyframe states as reference errors (NED, normalized like
    reference_errors; the sign is irrelevant to the second moments)."""
    refk, ks = m["ref"], np.flatnonzero(m["on_ref"])
    att, pos, vel = (np.zeros((ks.size, 3)) for _ in range(3))
    for i, k in enumerate(ks):
        r = est.atPose3(fx.X(int(k))).rotation().matrix()
        d = sample.at(fx.X(int(k)))
        att[i], pos[i] = r @ d[:3], r @ d[3:]
        vel[i] = sample.at(fx.V(int(k)))
    return _normalized(refk, ks, {"att": att, "pos": pos, "vel": vel})


def _normalized(refk, ks: np.ndarray, errs_e: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ECEF errors at keyframes ks to NED, divided by the reported sigma per axis."""
    c_ne = refk.c_ne[ks]
    c_en = np.swapaxes(c_ne, -1, -2)
    covs = {"att": refk.att_cov_e, "pos": refk.pos_cov_e, "vel": refk.vel_cov_e}
    out = {}
    for f, e in errs_e.items():
        ned = c_en @ covs[f][ks] @ c_ne
        out[f] = np.einsum("kji,kj->ki", c_ne, e) / np.sqrt(np.einsum("kii->ki", ned))
    return out


def draw_posterior(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values, cov_of,
                   rng: np.random.Generator, chunk_keyframes: int
                   ) -> tuple[list[gtsam.VectorValues], str]:
    """POSTERIOR_SAMPLES posterior draws (posterior_samples), or none where the linear
    system cannot be solved; with a line saying which."""
    try:
        draws = posterior_samples(graph, est, cov_of, POSTERIOR_SAMPLES, rng,
                                  chunk_keyframes)
        return draws, f"residuals plus {POSTERIOR_SAMPLES} posterior draws"
    except RuntimeError as exc:          # an indeterminate linear system
        return [], f"residuals only (posterior draws failed: {str(exc).splitlines()[0]})"


def fit_all(est: gtsam.Values, m: dict, used: dict[str, bool], cfg,
            draws: list[gtsam.VectorValues]) -> dict[str, FamilyFit]:
    """The fits of the families the graph uses (``used``: family -> in the graph), by one
    EM step for the variance components: the errors' second moments given the data are the
    residuals' plus the posterior covariance of the states (from the posterior draws),
    E[e_k e_k+l] = r_k r_k+l + Cov(x_k, x_k+l | data)."""
    dt_s = cfg.keyframe_dt_s
    errs = reference_errors(est, m)
    runs = _runs(m["on_ref"], m["times"], dt_s)
    draws = [_sample_errors(d, est, m) for d in draws]
    out = {}
    for f in FAMILIES:
        if not used.get(f):
            continue
        fit = fit_family(f, errs[f], runs, dt_s, [d[f] for d in draws])
        if fit is not None:
            out[f] = fit
    return out


def to_config(cfg, fits: dict[str, FamilyFit]):
    """A copy of SmootherConfig cfg with the fitted families' scales and taus, solved with
    the errors' Gauss-Markov part as variables (``reference_error_model="augmented"``,
    exact for white plus Gauss-Markov errors). A round moves each scale and tau by at most
    MAX_STEP: a fit feeds the next solve, whose residuals the next fit sees, and damping
    keeps the loop from running away where the data determine a family weakly."""
    model = cfg.reference
    for f, fit in fits.items():
        now = model.family(f)
        model = model.with_family(f, gm_scale=step(now.gm_scale, float(np.sqrt(fit.gm_var))),
                                  white_scale=step(now.white_scale,
                                                   float(np.sqrt(fit.white_var))),
                                  tau_s=step(now.tau_s, fit.tau_s))
    return replace(cfg, reference=model, reference_error_model="augmented")


#: Largest factor by which one adaptation round changes a scale or a tau.
MAX_STEP = 2.0


def step(old: float, new: float) -> float:
    """new, but at most MAX_STEP times or 1/MAX_STEP of old (a fit of zero included: one
    round's zero must not remove a component the next round's residuals would need)."""
    if old <= 0.0:
        return new
    return float(np.clip(new, old / MAX_STEP, old * MAX_STEP))


def model_of(cfg) -> dict[str, dict]:
    """The reference error model a SmootherConfig holds, per family (scales of the
    reported sigmas, tau, floor)."""
    out = {}
    for f in FAMILIES:
        m = cfg.reference.family(f)
        out[f] = {"factors": cfg.reference_error_model, "gm_sigma_scale": m.gm_scale,
                  "white_sigma_scale": m.white_scale, "tau_s": m.tau_s, "floor": m.floor}
    return out


def changed(old: dict[str, dict], new: dict[str, dict]) -> float:
    """Largest relative change between two models (model_of): of a family's scales, against
    its total sigma scale sqrt(gm^2 + white^2) (a component that halves each round while far
    below the other does not hold the loop open); of tau, where its Gauss-Markov part is
    more than NEGLIGIBLE_PART of that total."""
    worst = 0.0
    for f in FAMILIES:
        o, n = old[f], new[f]
        total = max(np.hypot(o["gm_sigma_scale"], o["white_sigma_scale"]),
                    np.hypot(n["gm_sigma_scale"], n["white_sigma_scale"]))
        if total <= 0.0:
            continue
        for key in ("gm_sigma_scale", "white_sigma_scale"):
            worst = max(worst, abs(o[key] - n[key]) / total)
        if max(o["gm_sigma_scale"], n["gm_sigma_scale"]) > NEGLIGIBLE_PART * total:
            a, b = o["tau_s"], n["tau_s"]
            worst = max(worst, abs(a - b) / max(a, b, 1e-300))
    return worst


#: A Gauss-Markov part below this fraction of its family's total sigma scale: its tau does
#: not count in the convergence test (``changed``).
NEGLIGIBLE_PART = 0.1


def describe(fits: dict[str, FamilyFit]) -> dict[str, dict]:
    """The fits as JSON (sigma scales, not variances)."""
    out = {}
    for f, fit in fits.items():
        d = asdict(fit)
        d["gm_sigma_scale"] = float(np.sqrt(fit.gm_var))
        d["white_sigma_scale"] = float(np.sqrt(fit.white_var))
        out[f] = d
    return out
