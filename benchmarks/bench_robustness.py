"""Both estimators on logs that memscal's own simulator would not make: the independent
simulation mode (memscal.sim.independent) with one perturbation per row, x {smoother,
filter} x {with, without reference IMU}, over several seeds.

    python benchmarks/bench_robustness.py [--seeds 1 2 3 4 5] [--rows phase_5ms jitter_0.7ms]
        [--jobs 2] [--driving 600] [--out runs.jsonl]
    python benchmarks/bench_robustness.py --combine a.jsonl b.jsonl    # pool earlier runs

Each drive: gkv10-bench unit (factory coefficients applied), 120 s standing + 600 s driving,
the reference's default error processes unless the row changes them. Per row and estimator
it prints the smallest within-3-sigma count over the seeds (of 24 coefficients), the mean
NEES over the seeds with the 99 % chi-square band of that mean (24 dof), the mean
chi2/dim per observation family and the verdicts of ``report["quality"]``.

Bounds (exit status 1 where a row misses):
- rows of kind "timing" (clocks, phases, jitter, offsets, mounting, lever arm, outages,
  dropouts): every seed >= 23/24 within 3 sigma and the mean NEES inside the band;
- rows of kind "mismatch" (reference error processes that differ from what the estimators
  assume, with no adaptation): either the same bounds, or every seed's verdict is "warn" or
  "fail" -- the result says that its fit is inconsistent instead of printing confident
  sigmas.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from memscal.ekf import EkfConfig, chi2_band, run_ekf
from memscal.ekf.result import coefficient_vector as ekf_vector
from memscal.graph import SmootherConfig, calibrate
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import (
    IndependentConfig,
    ReferenceErrors,
    StreamTiming,
    simulate_independent,
)

# name: (kind, description, config changes)
ROWS = {
    "grid": ("timing", "all streams on one grid (the old simulator's assumption)", {}),
    "phase_2.5ms": ("timing", "MEMS at 100 Hz, 2.5 ms after the reference IMU's samples",
                    {"mems": StreamTiming(100.0, phase_s=2.5e-3)}),
    "phase_5ms": ("timing", "MEMS at 100 Hz, 5 ms after the reference IMU's samples",
                  {"mems": StreamTiming(100.0, phase_s=5e-3)}),
    "offset_+20us": ("timing", "stored mems_time_offset_s +20 us that the stamps do not have",
                     {"declare_mems_offset": 20e-6}),
    "offset_-20us": ("timing", "stored mems_time_offset_s -20 us that the stamps do not have",
                     {"declare_mems_offset": -20e-6}),
    "delay_40ms_declared": ("timing", "MEMS stamps 40 ms late, offset declared",
                            {"mems": StreamTiming(200.0, stamp_delay_s=0.04)}),
    "jitter_0.2ms": ("timing", "MEMS stamp jitter 0.2 ms (counter in the log)",
                     {"mems": StreamTiming(200.0, jitter_s=0.2e-3)}),
    "jitter_0.7ms": ("timing", "MEMS stamp jitter 0.7 ms at 200 Hz (counter in the log)",
                     {"mems": StreamTiming(200.0, jitter_s=0.7e-3)}),
    "jitter_0.2ms_no_counter": ("timing", "MEMS stamp jitter 0.2 ms, no sample counter",
                                {"mems": StreamTiming(200.0, jitter_s=0.2e-3),
                                 "mems_counter": False}),
    "clock_50ppm": ("timing", "MEMS oscillator 50 ppm fast, 1.7 ms phase",
                    {"mems": StreamTiming(200.0, phase_s=1.7e-3, rate_error_ppm=50.0)}),
    "mounting_lever": ("timing", "MEMS mounted (180, -7, 185) deg at (0.8, -0.4, -0.3) m",
                       {"mounting_rpy_deg": (180.0, -7.0, 185.0),
                        "lever_arm_m": (0.8, -0.4, -0.3)}),
    "outage_30s": ("timing", "30 s reference outage while driving (nav and its IMU)",
                   {"reference_outages": ((400.0, 30.0),),
                    "reference_imu_outages": ((400.0, 30.0),)}),
    "outage_30s_nav_only": ("timing", "30 s outage of the reference solution only",
                            {"reference_outages": ((400.0, 30.0),)}),
    "mems_dropouts": ("timing", "MEMS samples lost: 3 x 0.5 s",
                      {"mems_dropouts": ((250.0, 0.5), (430.0, 0.5), (610.0, 0.5))}),
    "taus_60_10_60": ("mismatch", "reference error taus 60/10/60 s (assumed 300/60/300)",
                      {"reference_errors": ReferenceErrors.gauss_markov(60.0, 10.0, 60.0)}),
    "att_tau_30": ("mismatch", "reference attitude error tau 30 s (assumed 300)",
                   {"reference_errors": ReferenceErrors.gauss_markov(None, None, 30.0)}),
    "white_reference": ("mismatch", "white reference errors 0.05 m, 0.01 m/s, 0.005 deg",
                        {"reference_errors": ReferenceErrors.white()}),
    "sigma_3x": ("mismatch", "reference errors 3x the sigmas it reports",
                 {"reference_errors": ReferenceErrors.gauss_markov(sigma_scale=3.0,
                                                                   reported_scale=1 / 3)}),
    "sigma_0.3x": ("mismatch", "reference errors 0.3x the sigmas it reports",
                   {"reference_errors": ReferenceErrors.gauss_markov(sigma_scale=0.3,
                                                                     reported_scale=1 / 0.3)}),
}
ESTIMATORS = ("smoother", "filter")


def _config(row: str, seed: int, with_rimu: bool, driving_s: float) -> IndependentConfig:
    kw = dict(ROWS[row][2])
    if not with_rimu:
        kw["reference_imu"] = None
        kw.pop("reference_imu_outages", None)
    return IndependentConfig(seed=seed, driving_s=driving_s, stationary_s=120.0, **kw)


def run_case(args: tuple) -> list[dict]:
    """One drive, both estimators: a JSON line each (an estimator that fails on it gets a
    line with its error, which misses every bound)."""
    try:
        return _run_case(*args)
    except Exception as exc:          # a failure is a result here
        row, seed, with_rimu, _ = args
        return [{"row": row, "seed": seed, "reference_imu": with_rimu, "estimator": est,
                 "error": f"{type(exc).__name__}: {exc}".splitlines()[0],
                 "within_3_sigma": 0, "nees": float("inf"), "chi2_per_dim": {},
                 "verdict": "error", "run_time_s": 0.0} for est in ESTIMATORS]


def _run_case(row: str, seed: int, with_rimu: bool, driving_s: float) -> list[dict]:
    sim = simulate_independent(_config(row, seed, with_rimu, driving_s))
    out = []
    t0 = time.perf_counter()
    sres = calibrate(sim.log, SmootherConfig())
    t_s = time.perf_counter() - t0
    cmp = compare_with_truth(sres, sim.truth)
    out.append({"row": row, "seed": seed, "reference_imu": with_rimu, "estimator": "smoother",
                "within_3_sigma": cmp["within_3_sigma"], "nees": cmp["nees"],
                "chi2_per_dim": sres.report["quality"]["chi2_per_dim"],
                "verdict": sres.report["quality"]["verdict"], "run_time_s": t_s})
    t0 = time.perf_counter()
    eres = run_ekf(sim.log, EkfConfig())
    t_e = time.perf_counter() - t0
    err = ekf_vector(eres.coefficients) - ekf_vector(sim.truth)
    cov = eres.calibration_covariance
    out.append({"row": row, "seed": seed, "reference_imu": with_rimu, "estimator": "filter",
                "within_3_sigma": int(np.sum(np.abs(err) <= 3.0 * np.sqrt(np.diag(cov)))),
                "nees": float(err @ np.linalg.solve(cov, err)),
                "chi2_per_dim": eres.report["quality"]["chi2_per_dim"],
                "verdict": eres.report["quality"]["verdict"], "run_time_s": t_e})
    return out


def summarize(lines: list[dict]) -> int:
    """Print the table; returns the number of rows that miss their bound."""
    groups: dict[tuple, list[dict]] = {}
    for ln in lines:
        groups.setdefault((ln["row"], ln["reference_imu"], ln["estimator"]), []).append(ln)
    print(f"{'row':<24} {'ref IMU':<7} {'estimator':<9} {'seeds':>5} {'min in 3σ':>9} "
          f"{'mean NEES':>9} {'99% band':>13} {'verdicts':<18} {'ok':<4} chi2/dim")
    misses = 0
    for (row, rimu, est), ls in sorted(groups.items(), key=lambda kv: (
            list(ROWS).index(kv[0][0]), not kv[0][1], ESTIMATORS.index(kv[0][2]))):
        n = len(ls)
        nees = float(np.mean([x["nees"] for x in ls]))
        lo, hi = chi2_band(24, n, 0.99)
        worst = min(x["within_3_sigma"] for x in ls)
        verdicts = {v: sum(x["verdict"] == v for x in ls)
                    for v in ("pass", "warn", "fail", "error")}
        meets = worst >= 23 and lo <= nees <= hi
        flagged = all(x["verdict"] in ("warn", "fail") for x in ls)
        ok = meets or (ROWS[row][0] == "mismatch" and flagged)
        misses += not ok
        fams = sorted({k for x in ls for k in x["chi2_per_dim"]})
        chi = ", ".join(f"{k} {np.mean([x['chi2_per_dim'].get(k, np.nan) for x in ls]):.2f}"
                        for k in fams if not k.endswith("prior") and k != "drift")
        vtxt = "/".join(f"{verdicts[v]}{v[0]}" for v in ("pass", "warn", "fail", "error")
                        if verdicts[v])
        status = "ok" if meets else ("flag" if ok else "MISS")
        print(f"{row:<24} {'yes' if rimu else 'no':<7} {est:<9} {n:>5} {worst:>6}/24 "
              f"{nees:>9.1f} {lo:>6.1f}-{hi:<6.1f} {vtxt:<18} {status:<4} {chi}")
    return misses


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    ap.add_argument("--reference-imu", choices=("both", "yes", "no"), default="both")
    ap.add_argument("--driving", type=float, default=600.0, metavar="S")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--out", metavar="RUNS.jsonl", help="also write the JSON lines here")
    ap.add_argument("--combine", nargs="+", metavar="RUNS.jsonl",
                    help="summarize earlier runs instead of running")
    args = ap.parse_args(argv)
    if args.combine:
        lines = [json.loads(x) for p in args.combine for x in open(p) if x.strip()]
        return 1 if summarize(lines) else 0
    rimus = {"both": (True, False), "yes": (True,), "no": (False,)}[args.reference_imu]
    cases = [(r, s, m, args.driving) for r in args.rows for m in rimus for s in args.seeds]
    t0 = time.perf_counter()
    lines = []
    out = open(args.out, "w") if args.out else None
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for k, res in enumerate(pool.map(run_case, cases)):
            lines += res
            for ln in res:
                if out:
                    out.write(json.dumps(ln) + "\n")
                    out.flush()
            print(f"[{k + 1}/{len(cases)}] {res[0]['row']} seed {res[0]['seed']} ref IMU "
                  f"{res[0]['reference_imu']}: " + ", ".join(
                      f"{x['estimator']} {x['within_3_sigma']}/24 NEES {x['nees']:.1f} "
                      f"{x['verdict']}" for x in res), file=sys.stderr, flush=True)
    if out:
        out.close()
    misses = summarize(lines)
    print(f"{len(cases)} drives in {time.perf_counter() - t0:.0f} s; rows missing their bound: "
          f"{misses}")
    return 1 if misses else 0


if __name__ == "__main__":
    raise SystemExit(main())
