"""The smoother on logs whose reference errors differ from what it assumes, and whose
factory file says nothing about the unit's noise: the self-tuning path (noise from the
log's static span, memscal.noise.auto; reference error model from the residuals,
memscal.graph.reference_fit).

    python benchmarks/bench_self_tuning.py [--seeds 1 2 3 4 5] [--driving 3600]
        [--rows white gm_0.2x ...] [--jobs 2] [--out runs.jsonl] [--no-fit-drift]

Each drive: the independent simulator (memscal.sim.independent), gkv10-bench unit with
gyro white noise 0.05 deg/sqrt(h), no noise model in the log, no reference IMU (the
increment information comes from the reference attitude and velocity), 120 s standing
then ``--driving`` s. Rows:

- white: reference errors white, 0.005 deg, 0.01 m/s, 0.05 m (a post-processed truth);
- gm_<k>x: the default Gauss-Markov reference errors with sigmas and correlation times k
  times the assumed ones (the log reports the assumed sigmas);
- consumer_agile[_no_rimu]: the consumer profile (gyro bias 0.5 deg/s, 1 % scale, 0.5 deg
  misalignment, 0.25 deg/sqrt(h)) with no factory coefficients (the broad prior of an
  unknown unit, zero mean) on the agile trajectory, 60 s still + 600 s, with and without
  reference IMU; bounds without the gyro-floor test (another ARW), verdict pass required.

Per row: the smallest within-3-sigma count over the seeds (of 24), the mean NEES with the
99 % band of that mean, the gyro-bias RMS error against the information floor ARW/sqrt(T),
the verdicts, whether the reference model was adapted and the run time. Bounds (exit status
1 where a row misses): >= 95 % of all coefficients within 3 sigma, the mean NEES in its
band, gyro-bias RMS <= 1.3 ARW/sqrt(T).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from memscal.ekf import chi2_band
from memscal.graph import SmootherConfig, calibrate
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import IndependentConfig, ReferenceErrors, simulate_independent

ARW_RAD_SQRT_S = 0.05 * math.pi / 180.0 / 60.0


def _reference(row: str) -> ReferenceErrors:
    if row == "white":
        return ReferenceErrors.white()
    k = float(row.split("_")[1].rstrip("x"))
    from memscal.sim import profiles

    r = profiles.REFERENCE
    return ReferenceErrors.gauss_markov(r.pos_tau_s * k, r.vel_tau_s * k, r.att_tau_s * k,
                                        sigma_scale=k, reported_scale=1.0 / k)


ROWS = ("white", "gm_0.2x", "gm_0.5x", "gm_2x", "gm_5x", "consumer_agile",
        "consumer_agile_no_rimu")


def _config(row: str, seed: int, driving_s: float) -> IndependentConfig:
    if row.startswith("consumer"):
        # a unit nobody describes, from a zero prior, on a handheld/drone-like path
        kw = {"reference_imu": None} if row.endswith("no_rimu") else {}
        return IndependentConfig(seed=seed, profile="consumer", trajectory="agile",
                                 driving_s=600.0, stationary_s=60.0,
                                 factory_coefficients=False, **kw)
    return IndependentConfig(seed=seed, driving_s=driving_s, stationary_s=120.0,
                             reference_imu=None, reference_errors=_reference(row),
                             gyro_noise_density=ARW_RAD_SQRT_S, factory_noise=False)


def run_case(args: tuple) -> dict:
    row, seed, driving_s, fit_drift = args
    cfg = _config(row, seed, driving_s)
    sim = simulate_independent(cfg)
    t0 = time.perf_counter()
    try:
        res = calibrate(sim.log, SmootherConfig(adapt_drift=fit_drift))
    except Exception as exc:             # a failure is a result here
        return {"row": row, "seed": seed, "error": str(exc).splitlines()[0],
                "within_3_sigma": 0, "nees": float("inf"), "gyro_bias_error_rad_s": [1.0] * 3,
                "duration_s": driving_s + 120.0, "verdict": "error", "run_time_s": 0.0}
    cmp = compare_with_truth(res, sim.truth)
    rm = res.report["reference_model"] or {}
    return {"row": row, "seed": seed, "within_3_sigma": cmp["within_3_sigma"],
            "nees": cmp["nees"],
            "gyro_bias_error_rad_s": [cmp["error"][f"gyro.bias[{i}]"] for i in range(3)],
            "gyro_bias_sigma_rad_s": res.sigma[:3].tolist(),
            "error_sigma": cmp["error_sigma"],
            "duration_s": float(sim.log.mems.time_s[-1] - sim.log.mems.time_s[0]),
            "verdict": res.report["quality"]["verdict"],
            "chi2_per_dim": res.report["quality"]["chi2_per_dim"],
            "reasons": res.report["quality"]["reasons"],
            "adapted": bool(rm.get("adapted")), "reference_model_used": rm.get("used"),
            "settled": rm.get("converged", True),
            "rounds": [{k: r.get(k) for k in ("round", "model_change", "result_shift_sigma",
                                              "result_sigma_change")}
                       for r in rm.get("rounds", [])],
            "noise": res.report["noise_model"]["source"],
            "drift_search": [{k: x[k] for k in ("triad", "used", "likelihood_gain",
                                                "sigma_factor", "tau_s", "seconds")}
                             for x in res.report["drift_model"]["search"]],
            "run_time_s": time.perf_counter() - t0}


def summarize(lines: list[dict]) -> int:
    groups: dict[str, list[dict]] = {}
    for ln in lines:
        groups.setdefault(ln["row"], []).append(ln)
    misses = 0
    print(f"{'row':24s} {'seeds':>5s} {'min in 3s':>9s} {'all in 3s':>9s} {'mean NEES':>9s} "
          f"{'99% band':>13s} {'bg RMS/floor':>12s} {'bg sig/floor':>12s}  verdicts  adapted  "
          "time")
    for row, ls in groups.items():
        n = len(ls)
        lo, hi = chi2_band(24, n, 0.99)
        mean_nees = float(np.mean([x["nees"] for x in ls]))
        frac = sum(x["within_3_sigma"] for x in ls) / (24.0 * n)
        verdicts = ",".join(sorted({x["verdict"] for x in ls}))
        floors = [ARW_RAD_SQRT_S / math.sqrt(x["duration_s"]) for x in ls]
        rms = math.sqrt(np.mean([np.mean(np.square(x["gyro_bias_error_rad_s"])) / f**2
                                 for x, f in zip(ls, floors, strict=True)]))
        sig = float(np.mean([np.mean(x.get("gyro_bias_sigma_rad_s", [np.nan])) / f
                             for x, f in zip(ls, floors, strict=True)]))
        consumer = row.startswith("consumer")
        ok = (frac >= 0.95 and lo <= mean_nees <= hi and (consumer or rms <= 1.3)
              and (not consumer or verdicts == "pass"))
        misses += not ok
        adapted = sum(x.get("adapted", False) for x in ls)
        t = np.mean([x["run_time_s"] for x in ls])
        print(f"{row:24s} {n:5d} {min(x['within_3_sigma'] for x in ls):9d} {100 * frac:8.1f}% "
              f"{mean_nees:9.1f} [{lo:5.1f},{hi:5.1f}] {rms:12.2f} {sig:12.2f}  "
              f"{verdicts:9s} {adapted}/{n}  {t:5.0f} s {'' if ok else '  MISSES ITS BOUND'}")
    print(f"rows missing their bound: {misses}")
    return misses


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--rows", nargs="+", default=list(ROWS))
    ap.add_argument("--driving", type=float, default=3600.0, help="driving time, s")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fit-drift", action=argparse.BooleanOptionalAction, default=True,
                    help="choose the drift model by maximum likelihood (adapt_drift, the "
                         "default) or keep the default guess (--no-fit-drift)")
    ap.add_argument("--out", help="append a JSON line per drive to this file")
    ap.add_argument("--combine", nargs="+", help="summarize earlier --out files instead")
    a = ap.parse_args(argv)
    if a.combine:
        lines = [json.loads(x) for p in a.combine for x in open(p) if x.strip()]
        return 1 if summarize(lines) else 0
    cases = [(r, s, a.driving, a.fit_drift) for r in a.rows for s in a.seeds]
    t0 = time.perf_counter()
    lines = []
    with ProcessPoolExecutor(a.jobs) as ex:
        for i, ln in enumerate(ex.map(run_case, cases), 1):
            lines.append(ln)
            print(f"[{i}/{len(cases)}] {ln['row']} seed {ln['seed']}: {ln['within_3_sigma']}/24 "
                  f"NEES {ln['nees']:.1f} {ln['verdict']} ({ln['run_time_s']:.0f} s)",
                  file=sys.stderr, flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(ln) + "\n")
    print(f"{len(cases)} drives in {time.perf_counter() - t0:.0f} s")
    return 1 if summarize(lines) else 0


if __name__ == "__main__":
    sys.exit(main())
