"""One comparison run: both estimators on one log, their free-inertial dS, the user's
estimates and the truth compared (run_comparison).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

from memscal import __version__
from memscal.coefficients import (
    COEFFICIENT_NAMES,
    CoefficientSet,
)
from memscal.compare.estimate import (
    GROUPS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    Estimate,
    EstimateHistory,
    estimate_from_coefficients,
    estimate_to_coefficients,
)
from memscal.compare.stats import compare_estimates, safe_ratio
from memscal.ekf import model as M


@dataclass
class Comparison:
    """What run_comparison produced: the JSON document (``document``), the estimates
    (keys filter, smoother, user), the truth, the free-inertial runs per set and the
    estimators' own results."""

    document: dict[str, Any]
    estimates: dict[str, Estimate]
    truth: CoefficientSet | None
    free_inertial: dict[str, Any]
    smoother_result: Any
    ekf_result: Any


def _ekf_estimate(res) -> Estimate:
    """Filter result -> Estimate in COEFFICIENT_NAMES order (its own covariance order is
    bg, vec Kg, ba, vec Ka; mapped by name)."""
    c = res.coefficients
    perm_a = np.asarray([list(res.calibration_names).index(n) for n in COEFFICIENT_NAMES])
    cov = np.asarray(res.calibration_covariance)[np.ix_(perm_a, perm_a)]
    est = estimate_from_coefficients(c, "filter", cov, {
        "kind": "ekf", "detail": c.source_detail, "module": "memscal.ekf"})
    # history: coefficients after each update, sigmas of the calibration error states
    h = res.history
    names = list(h.state_names)
    cols = [names.index(M.CAL_NAMES[k]) for k in M.TO_COEFFICIENT_ORDER]
    value = np.hstack([h.gyro_bias, h.accel_bias, h.gyro_matrix, h.accel_matrix])
    est.history = EstimateHistory(np.asarray(h.time_s, float), value,
                                  np.asarray(h.sigma)[:, cols])
    return est


def _smoother_estimate(res) -> Estimate:
    est = estimate_from_coefficients(res.coefficients, "smoother", np.asarray(res.covariance),
                                     {"kind": "smoother", "detail":
                                      res.coefficients.source_detail, "module": "memscal.graph"})
    if res.partials:
        est.history = EstimateHistory(
            np.array([p.time_s for p in res.partials], float),
            np.array([np.asarray(p.calibration)[:24] for p in res.partials], float),
            np.array([np.asarray(p.sigma)[:24] for p in res.partials], float))
    return est


def _ds_curve(fi, max_points: int = 1000) -> dict[str, Any]:
    t = fi.time_s - fi.start_s
    n = t.size
    if n > max_points:
        idx = np.unique(np.concatenate([np.linspace(0, n - 1, max_points).round().astype(int),
                                        [int(np.argmax(fi.ds_m)), n - 1]]))
    else:
        idx = np.arange(n)
    return {"time_since_start_s": t[idx], "ds_m": fi.ds_m[idx]}


def run_comparison(log, *, truth: CoefficientSet | None = None,
                   factory: CoefficientSet | None = None, user: Estimate | None = None,
                   smoother_config=None, ekf_config=None,
                   progress: Callable[[str, float], None] | None = None,
                   partial: Callable[[float, Any], None] | None = None,
                   log_path: str = "", inputs: dict[str, Any] | None = None,
                   history_points: int = 400) -> Comparison:
    """Run the smoother and the filter on ``log`` (a CalibrationLog), compare them (and the
    user's estimate, the truth), navigate freely with each coefficient set, and build the
    comparison document (docs/compare.md). ``factory``: prior of both estimators and the
    'factory' free-inertial set (raw data); ``progress(phase, fraction)``;
    ``partial(fraction, estimate)`` receives the smoother's partial estimates
    (memscal.graph.smoother.PartialEstimate) while it streams."""
    from memscal.ekf import EkfConfig, run_ekf
    from memscal.gnss_reference import reference_kind, with_gnss_reference
    from memscal.graph import SmootherConfig, calibrate
    from memscal.nav import metrics
    from memscal.nav.free_inertial import free_inertial

    if reference_kind(log) != "ins":
        # one alignment and time-offset search for both estimators and the free-inertial runs
        log = with_gnss_reference(log)
    report = progress or (lambda phase, frac: None)
    t_all = time.perf_counter()
    report("smoother", 0.0)
    t0 = time.perf_counter()

    def smoother_progress(phase: str, frac: float, est) -> None:
        report("smoother", 0.6 * frac)
        if est is not None and partial is not None:
            partial(0.6 * frac, est)

    sres = calibrate(log, smoother_config or SmootherConfig(), factory=factory,
                     progress=smoother_progress)
    t_smoother = time.perf_counter() - t0
    report("filter", 0.6)
    t0 = time.perf_counter()
    eres = run_ekf(log, ekf_config or EkfConfig(), factory=factory,
                   progress=lambda phase, frac: report("filter", 0.6 + 0.25 * frac))
    t_filter = time.perf_counter() - t0

    estimates = {"filter": _ekf_estimate(eres), "smoother": _smoother_estimate(sres)}
    if user is not None:
        estimates["user"] = user
    table = compare_estimates(estimates, truth)

    # ---- free-inertial proof
    report("free-inertial", 0.85)
    meta = log.metadata
    applied = meta.factory_coefficients is not None
    sets: list[tuple[str, CoefficientSet | None, str]] = [
        ("as_logged", None, "the logged data as recorded: factory coefficients already "
         "applied by the unit" if applied else "the logged (raw) data, no correction")]
    if factory is not None:
        sets.append(("factory", factory, "the --factory coefficients removed"))
    sets.append(("filter", eres.coefficients, "the filter's (EKF) estimate removed"))
    sets.append(("smoother", sres.coefficients, "the smoother's estimate removed"))
    if truth is not None:
        sets.append(("truth", truth, "the true coefficients removed (systematic part only)"))
    if user is not None:
        sets.append(("user", estimate_to_coefficients(user),
                     "the user's estimate removed (coefficients not given taken as 0)"))
    t0 = time.perf_counter()
    fis: dict[str, Any] = {}
    fi_doc: dict[str, Any] = {}
    for k, (label, coeffs, what) in enumerate(sets):
        fi = free_inertial(log, coeffs)
        fis[label] = fi
        dur = float(fi.time_s[-1] - fi.start_s)
        fi_doc[label] = {
            "description": what, "duration_s": dur, "final_ds_m": fi.final_ds_m,
            "max_ds_m": fi.max_ds_m,
            "time_of_max_s": float(fi.time_s[int(np.argmax(fi.ds_m))] - fi.start_s),
            "equivalent_gyro_drift_rad_s": metrics.equivalent_gyro_drift_rad_s(
                fi.ds_m, fi.time_s - fi.start_s),
            "curve": _ds_curve(fi)}
        report("free-inertial", 0.85 + 0.15 * (k + 1) / len(sets))
    base = fi_doc["as_logged"]["max_ds_m"]
    for d in fi_doc.values():
        d["as_logged_over_this_max_ds"] = safe_ratio(base, d["max_ds_m"])
    t_fi = time.perf_counter() - t0
    first = next(iter(fis.values()))

    span = float(min(log.mems.time_s[-1], log.reference.time_s[-1])
                 - max(log.mems.time_s[0], log.reference.time_s[0]))
    ek = eres.report["ekf"]
    doc: dict[str, Any] = {
        "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION,
        "software": f"memscal {__version__}",
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "log": {"path": str(log_path), "unit_serial": meta.unit_serial,
                "imu_model": meta.imu_model, "start_s": float(log.mems.time_s[0]),
                "end_s": float(log.mems.time_s[-1]), "span_s": span,
                "stationary_end_s": meta.stationary_end_s,
                "data": "factory_applied" if applied else "raw",
                "reference_imu": log.reference_imu is not None,
                "reference_kind": reference_kind(log)},
        "inputs": dict(inputs or {}),
        "units": {"gyro_bias": "rad/s", "accel_bias": "m/s^2", "gyro_matrix": "1",
                  "accel_matrix": "1", "time": "s", "ds": "m",
                  "equivalent_gyro_drift": "rad/s",
                  "display": {g.name: {"unit": g.display_unit, "scale": g.display_scale}
                              for g in GROUPS}},
        "coefficient_order": list(COEFFICIENT_NAMES),
        "estimators": {k: {"label": e.label, **e.source} for k, e in estimates.items()},
        **table,
        "free_inertial": {"start_s": first.start_s, "end_s": float(first.time_s[-1]),
                          "vertical": "aided", "sets": fi_doc},
        "run_times_s": {"smoother": t_smoother, "filter": t_filter, "free_inertial": t_fi,
                        "total": time.perf_counter() - t_all},
        "x_realtime": {"smoother": safe_ratio(span, t_smoother),
                       "filter": safe_ratio(span, t_filter)},
        "smoother": {"prior_source": sres.report.get("prior_source"),
                     "observability": sres.report.get("observability"),
                     "solver": sres.report.get("solver"),
                     "residuals": sres.report.get("residuals"),
                     "quality": sres.report.get("quality"),
                     "timing": sres.report.get("timing")},
        "filter": {"prior_source": ek.get("prior_source"),
                   "reference_increments": ek.get("reference_increments"),
                   "defaults_used": ek.get("defaults_used"),
                   "update_epochs": ek.get("update_epochs"),
                   "scalar_updates": ek.get("scalar_updates"),
                   "gate_sigma": ek.get("gate_sigma"), "gating": ek.get("gating"),
                   "run_time_s_own": ek.get("run_time_s"),
                   "quality": eres.report.get("quality"),
                   "timing": eres.report.get("timing")},
        "histories": {k: e.history.downsampled(history_points).to_json()
                      for k, e in estimates.items() if e.history is not None},
    }
    report("done", 1.0)
    return Comparison(doc, estimates, truth, fis, sres, eres)


# ------------------------------------------------------------------------------- output
