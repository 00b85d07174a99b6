"""Smoother vs Kalman filter on the same simulated drives (memscal.compare), the issue's check:
the smoother's coefficient errors are no larger than the filter's in any group.

    python benchmarks/bench_compare.py [--seeds 1 2 3 4 5 6] [--hours 1] [--profile gkv10-bench]
    python benchmarks/bench_compare.py --combine run1.out run2.out   # pool earlier runs

For each seed a drive is simulated (740 s stationary + ``--hours`` of driving, reference IMU,
factory coefficients applied by the unit; for the raw ``gkv10`` unit the profile's data
sheet is both estimators' prior) and both estimators run on the same log through
``memscal.compare.run_comparison`` (default configurations, nothing tuned here). One JSON
line per seed (with the 24 errors and sigmas of each estimator, so that runs split over
cores can be pooled with ``--combine``), then a summary:

- per group (gyro bias, accel bias, Kg, Ka): the RMS over seeds and elements of the
  coefficient errors (estimate - truth) of the filter and the smoother in display units
  (deg/h, mg, ppm), their ratio smoother / filter with a 95 % paired-bootstrap interval over
  the seeds, the ratio the estimators' own sigmas predict (RMS of the sigmas: noise-free,
  meaningful when both are consistent), the RMS of the errors in each estimator's own sigmas
  (≈ 1 for honest sigmas), the RMS of the smoother-minus-filter difference in filter sigmas;
  the same restricted to the coefficients the smoother calls well determined
  (posterior/prior sigma <= 0.5), for information;
- free-inertial dS maxima (km) of the as-logged, filter, smoother and true coefficients;
- run times of both estimators.

The check, per group: the smoother's errors are no larger than the filter's when the
ratio of the RMS errors is <= 1, or when it exceeds 1 by less than its Monte-Carlo noise
(the 95 % interval reaches down to 1) and the ratio the sigmas predict is <= 1.001. Why not the
ratio alone: for constant parameters of a nearly linear problem the filter's final estimate
is the smoother's (on gkv10-bench they differ by 0.01-0.05 sigma per coefficient), so the
expected ratio is the sigma ratio (0.9995-0.9999) and a finite set of seeds lands on either
side of 1 by about +-1 %. Each group's verdict is printed: "smaller", "equal within the
Monte-Carlo noise", or "LARGER" (the interval lies above 1, or the smoother's sigmas are
larger than the filter's by more than 0.1 %). Exit status 1 if a group is LARGER, else 0.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from memscal.compare import COEFFICIENT_NAMES, GROUPS, coefficient_vector, run_comparison
from memscal.graph import SmootherConfig
from memscal.sim.drive import SimConfig, simulate
from memscal.sim.profiles import PROFILES, factory_prior

EST = ("filter", "smoother")
BOOTSTRAP = 2000          # paired bootstrap resamples of the seeds for the ratio's CI
#: the sigmas may predict a ratio this much above 1 for "equal": 0.1 % of a 0.013 deg/h
#: error is 1.3e-5 deg/h (with the same observations the smoother's z-gyro-bias sigma is
#: 0.17 % above the filter's, docs/compare.md)
PREDICTED_TOLERANCE = 1e-3


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def run_seed(seed: int, hours: float, profile: str, standstill: bool = False) -> dict:
    """Simulate one drive, run both estimators, return the per-seed row (JSON types)."""
    sim = simulate(SimConfig(profile=profile, seed=seed, driving_s=3600 * hours))
    # a raw unit's log (profile gkv10) carries no factory coefficients: both estimators then
    # take the profile's data sheet (zero mean, its sigmas, drift and noise) as their prior,
    # the same for both, instead of their different built-in defaults
    factory = (None if sim.log.metadata.factory_coefficients is not None
               else factory_prior(PROFILES[profile]))
    cmp = run_comparison(sim.log, truth=sim.truth, factory=factory,
                         smoother_config=SmootherConfig(use_standstill=standstill))
    doc = cmp.document
    tv = coefficient_vector(sim.truth)
    row = {"seed": seed, "span_s": round(doc["log"]["span_s"], 1)}
    for g in GROUPS:
        grp = doc["groups"][g.name]
        row[g.name] = {
            **{f"{k}_rms_error_{g.display_unit}": round(
                grp["estimates"][k]["rms_error"] / g.display_scale, 5) for k in EST},
            **{f"{k}_rms_error_sigmas": round(
                grp["estimates"][k]["rms_error_in_own_sigmas"], 3) for k in EST},
            "smoother_over_filter": round(grp["smoother_over_filter"]["rms_error"], 4),
            "rms_difference_sigmas": round(
                grp["differences"]["smoother_minus_filter"]["rms_in_sigmas"], 3)}
    ov = doc["overall"]["estimates"]
    row["nees_24"] = {k: round(ov[k]["nees"], 2) for k in EST}
    row["max_ds_km"] = {n: round(d["max_ds_m"] / 1e3, 3)
                        for n, d in doc["free_inertial"]["sets"].items()}
    row["run_s"] = {k: round(doc["run_times_s"][k], 2) for k in EST}
    ratio = doc["smoother"]["observability"]["posterior_over_prior_sigma"]
    row["well_determined_24"] = [bool(ratio[n] <= 0.5) for n in COEFFICIENT_NAMES]
    # per-element errors and sigmas (SI, COEFFICIENT_NAMES order) so that runs can be pooled
    row["error_24"] = {k: [float(f"{x:.7g}") for x in cmp.estimates[k].value - tv] for k in EST}
    row["sigma_24"] = {k: [float(f"{x:.7g}") for x in cmp.estimates[k].sigma] for k in EST}
    return row


def read_rows(paths: list[str]) -> list[dict]:
    """Per-seed rows (JSON lines with 'seed' and 'error_24') of earlier runs."""
    rows = {}
    for path in paths:
        with open(path) as fh:
            for line in fh:
                line = line.strip()
                if line.startswith('{"seed"'):
                    r = json.loads(line)
                    if "error_24" in r:
                        rows[r["seed"]] = r
    if not rows:
        raise SystemExit(f"no per-seed rows with error_24 in {', '.join(paths)}")
    return [rows[k] for k in sorted(rows)]


def _pooled_ratio(es: np.ndarray, ef: np.ndarray) -> float:
    return _rms(es) / _rms(ef)


def summarize(rows: list[dict], profile: str, hours: float) -> tuple[dict, list[str]]:
    """The summary over seeds and the list of failed group checks."""
    e = {k: np.array([r["error_24"][k] for r in rows]) for k in EST}
    s = {k: np.array([r["sigma_24"][k] for r in rows]) for k in EST}
    z = {k: e[k] / s[k] for k in EST}
    w = np.array([r["well_determined_24"] for r in rows])
    rng = np.random.default_rng(0)
    boot = rng.integers(0, len(rows), size=(BOOTSTRAP, len(rows)))
    groups, failed = {}, []
    for g in GROUPS:
        sl = g.index
        es, ef = e["smoother"][:, sl], e["filter"][:, sl]
        rms = {k: _rms(e[k][:, sl]) / g.display_scale for k in EST}
        ratio = rms["smoother"] / rms["filter"]
        ci = np.percentile([_pooled_ratio(es[b], ef[b]) for b in boot], [2.5, 97.5])
        predicted = {k: _rms(s[k][:, sl]) / g.display_scale for k in EST}
        mask = w[:, sl]
        rms_w = {k: _rms(e[k][:, sl][mask]) / g.display_scale for k in EST}
        better = int(np.sum((es**2).mean(axis=1) <= (ef**2).mean(axis=1)))
        groups[g.name] = {
            "unit": g.display_unit,
            "filter_rms_error": round(rms["filter"], 5),
            "smoother_rms_error": round(rms["smoother"], 5),
            "smoother_over_filter": round(ratio, 4),
            "smoother_over_filter_ci95": [round(float(x), 4) for x in ci],
            "predicted_rms_error": {k: round(v, 5) for k, v in predicted.items()},
            "predicted_smoother_over_filter": round(
                predicted["smoother"] / predicted["filter"], 4),
            "filter_rms_error_sigmas": round(_rms(z["filter"][:, sl]), 3),
            "smoother_rms_error_sigmas": round(_rms(z["smoother"][:, sl]), 3),
            "rms_smoother_minus_filter_sigmas": round(
                _rms((es - ef) / s["filter"][:, sl]), 4),
            "seeds_smoother_not_worse": f"{better}/{len(rows)}",
            "well_determined": {
                "elements": int(mask.sum()),
                "filter_rms_error": round(rms_w["filter"], 5),
                "smoother_rms_error": round(rms_w["smoother"], 5),
                "smoother_over_filter": round(rms_w["smoother"] / rms_w["filter"], 4)
                if mask.any() else None},
        }
        pred = predicted["smoother"] / predicted["filter"]
        if ratio <= 1.0:
            verdict = "smaller"
        elif ci[0] <= 1.0 and pred <= 1.0 + PREDICTED_TOLERANCE:
            verdict = "equal within the Monte-Carlo noise"
        else:
            verdict = "LARGER"
            failed.append(f"{g.name}: smoother/filter RMS error {ratio:.4f} (95% CI "
                          f"{ci[0]:.4f}-{ci[1]:.4f}, predicted by the sigmas {pred:.4f})")
        groups[g.name]["verdict"] = verdict
    ds = {n: [r["max_ds_km"][n] for r in rows] for n in rows[0]["max_ds_km"]}
    below = sum(a < b for a, b in zip(ds["smoother"], ds["filter"], strict=True))
    summary = {
        "summary": True, "profile": profile, "hours": hours,
        "seeds": [r["seed"] for r in rows], "groups": groups,
        "nees_24_mean": {k: round(float(np.mean([r["nees_24"][k] for r in rows])), 2)
                         for k in EST},
        "max_ds_km": {n: {"median": round(float(np.median(v)), 3),
                          "max": round(float(np.max(v)), 3)} for n, v in ds.items()},
        "smoother_ds_below_filter": f"{below}/{len(rows)}",
        "run_s_mean": {k: round(float(np.mean([r["run_s"][k] for r in rows])), 2)
                       for k in EST},
        "failed": failed,
    }
    return summary, failed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--profile", default="gkv10-bench")
    ap.add_argument("--standstill", action="store_true",
                    help="the smoother also uses the stretches at rest (SmootherConfig."
                         "use_standstill, off by default); the filter is unchanged")
    ap.add_argument("--combine", nargs="+", metavar="OUT",
                    help="summarize the per-seed lines of earlier runs' stdout instead of "
                         "running (e.g. two halves run in parallel)")
    args = ap.parse_args()

    if args.combine:
        rows = read_rows(args.combine)
    else:
        rows = []
        for seed in args.seeds:
            rows.append(run_seed(seed, args.hours, args.profile, args.standstill))
            print(json.dumps(rows[-1]), flush=True)
    summary, failed = summarize(rows, args.profile, args.hours)
    print(json.dumps(summary, indent=2))
    print("  group         unit    filter RMS   smoother RMS   ratio  95% CI         "
          "predicted  RMS err/σ f  RMS err/σ s  verdict", file=sys.stderr)
    for name, g in summary["groups"].items():
        lo, hi = g["smoother_over_filter_ci95"]
        print(f"  {name:<13} {g['unit']:<6} {g['filter_rms_error']:>11.5g} "
              f"{g['smoother_rms_error']:>14.5g} {g['smoother_over_filter']:>7.3f}  "
              f"{lo:.3f}-{hi:.3f}  {g['predicted_smoother_over_filter']:>9.4f} "
              f"{g['filter_rms_error_sigmas']:>12.3f} {g['smoother_rms_error_sigmas']:>12.3f}"
              f"  {g['verdict']}", file=sys.stderr)
    if failed:
        print("FAILED: " + "; ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
