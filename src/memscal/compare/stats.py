"""The comparison's statistics: differences of two estimates in combined sigmas, each
estimate's errors against a truth in units and in its own sigmas, per-group RMS, NEES and
smoother/filter ratios (compare_estimates).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from memscal.coefficients import (
    COEFFICIENT_NAMES,
    CoefficientSet,
)
from memscal.compare.estimate import GROUPS, PAIRS, Estimate, coefficient_vector, group_of


def difference_in_sigmas(a, sigma_a, b, sigma_b) -> np.ndarray:
    """``(a - b) / sqrt(sigma_a^2 + sigma_b^2)``, element-wise. A missing (NaN) sigma counts
    as 0; NaN where a value is missing or both sigmas are 0/missing."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    sa = np.nan_to_num(np.asarray(sigma_a, float), nan=0.0)
    sb = np.nan_to_num(np.asarray(sigma_b, float), nan=0.0)
    den = np.sqrt(sa * sa + sb * sb)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (a - b) / den
    return np.where(den > 0, out, np.nan)


def _own_sigmas(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        z = err / sigma
    return np.where(np.isfinite(sigma) & (sigma > 0), z, np.nan)


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if x.size else math.nan


def _nees(err: np.ndarray, est: Estimate, sl: slice) -> tuple[float, str, int]:
    """(NEES, what it used: "covariance" | "sigmas" | "none", degrees of freedom)."""
    e = err[sl]
    ok = np.isfinite(e)
    if not ok.any():
        return math.nan, "none", 0
    if est.covariance is not None and ok.all():
        cov = est.covariance[sl, sl]
        try:
            return float(e @ np.linalg.solve(cov, e)), "covariance", int(e.size)
        except np.linalg.LinAlgError:
            pass
    z = _own_sigmas(e, est.sigma[sl])
    z = z[np.isfinite(z)]
    return (float(z @ z), "sigmas", int(z.size)) if z.size else (math.nan, "none", 0)


def compare_estimates(estimates: dict[str, Estimate],
                      truth: CoefficientSet | None = None) -> dict[str, Any]:
    """Per-coefficient rows, per-group and overall summaries of the estimates (keys
    'filter', 'smoother' and optionally 'user') against each other and the truth.

    Returns {"coefficients": [row x 24], "groups": {group: summary}, "overall": {...}}; see
    docs/compare.md for every field. Values SI; NaN where not available.
    """
    tv = None if truth is None else coefficient_vector(truth)
    labels = [k for k in ("filter", "smoother", "user") if k in estimates]
    pairs = [(a, b) for a, b in PAIRS if a in estimates and b in estimates]
    diffs = {f"{a}_minus_{b}": (estimates[a].value - estimates[b].value,
                                difference_in_sigmas(estimates[a].value, estimates[a].sigma,
                                                     estimates[b].value, estimates[b].sigma))
             for a, b in pairs}
    errors = {}
    if tv is not None:
        for k in labels:
            err = estimates[k].value - tv
            errors[k] = (err, _own_sigmas(err, estimates[k].sigma))

    rows = []
    for i, name in enumerate(COEFFICIENT_NAMES):
        g = group_of(i)
        row: dict[str, Any] = {"name": name, "group": g.name, "unit": g.unit}
        for k in labels:
            row[k] = {"value": estimates[k].value[i], "sigma": estimates[k].sigma[i]}
        row["differences"] = {key: {"value": d[i], "in_sigmas": z[i]}
                              for key, (d, z) in diffs.items()}
        row["truth"] = None if tv is None else tv[i]
        if tv is not None:
            row["errors"] = {k: {"value": e[i], "in_own_sigmas": z[i]}
                             for k, (e, z) in errors.items()}
        rows.append(row)

    groups: dict[str, Any] = {}
    for g in GROUPS:
        sl = g.index
        summ: dict[str, Any] = {"title": g.title, "unit": g.unit, "count": sl.stop - sl.start,
                                "estimates": {}, "differences": {}}
        for k in labels:
            est = estimates[k]
            d: dict[str, Any] = {"provided": int(est.provided[sl].sum()),
                                 "rms_sigma": _rms(est.sigma[sl])}
            if tv is not None:
                err, z = errors[k]
                nees, nees_from, dof = _nees(err, est, sl)
                d.update({"rms_error": _rms(err[sl]), "max_abs_error": _max_abs(err[sl]),
                          "rms_error_in_own_sigmas": _rms(z[sl]),
                          "max_abs_error_in_own_sigmas": _max_abs(z[sl]),
                          "within_3_sigma": int(np.sum(np.abs(z[sl]) <= 3.0)),
                          "nees": nees, "nees_from": nees_from, "nees_dof": dof})
            summ["estimates"][k] = d
        for key, (dv, z) in diffs.items():
            summ["differences"][key] = {"rms_in_sigmas": _rms(z[sl]),
                                        "max_abs_in_sigmas": _max_abs(z[sl]),
                                        "rms_value": _rms(dv[sl])}
        if "filter" in estimates and "smoother" in estimates:
            f, s = summ["estimates"]["filter"], summ["estimates"]["smoother"]
            ratio = {"rms_sigma": safe_ratio(s["rms_sigma"], f["rms_sigma"])}
            if tv is not None:
                ratio["rms_error"] = safe_ratio(s["rms_error"], f["rms_error"])
            summ["smoother_over_filter"] = ratio
        groups[g.name] = summ

    overall: dict[str, Any] = {"estimates": {}}
    for k in labels:
        est = estimates[k]
        d = {"provided": int(est.provided.sum())}
        if tv is not None:
            err, z = errors[k]
            nees, nees_from, dof = _nees(err, est, slice(0, 24))
            d.update({"rms_error_in_own_sigmas": _rms(z), "max_abs_error_in_own_sigmas":
                      _max_abs(z), "within_3_sigma": int(np.sum(np.abs(z) <= 3.0)),
                      "nees": nees, "nees_from": nees_from, "nees_dof": dof})
        overall["estimates"][k] = d
    overall["differences"] = {key: {"rms_in_sigmas": _rms(z), "max_abs_in_sigmas": _max_abs(z)}
                              for key, (_, z) in diffs.items()}
    return {"coefficients": rows, "groups": groups, "overall": overall}


def safe_ratio(a: float, b: float) -> float:
    return a / b if (math.isfinite(a) and math.isfinite(b) and b > 0) else math.nan


# ------------------------------------------------------------------------- user estimates
