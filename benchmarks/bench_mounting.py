"""The set-up as estimated variables on the independent simulator: mountings of 180-degree
flips plus a few degrees and a lever arm declared 0.5 m wrong, none of it declared.

    python benchmarks/bench_mounting.py [--seeds 1 2 3 4 5] [--driving 600]
        [--rows flip_a flip_b flip_c bias_mounting lever] [--jobs 2] [--out runs.jsonl]

Rows (gkv10-bench unit unless said; the log declares mounting (0, 0, 0) and the true arm):
- flip_a / flip_b / flip_c: true mountings (180, -7, 185), (3, -178, 92), (0, 180, 90) deg,
  ``--estimate all``;
- bias_mounting: the bias-only unit (biases, drift, noise, no matrix errors: the unit a
  transfer alignment's model describes), mounting (3, -178, 92), ``--estimate
  bias,mounting,drift``;
- lever: true arm (0.4, -0.3, 0.9) m declared 0.5 m off along x, ``--estimate all``.

Per drive: the mounting's error in its sigmas (max over the axes), its sigma (deg), the
lever arm's error in sigmas (lever row), coefficients within 3 sigma of the estimated ones,
the verdict and the run time. Bounds (exit status 1 where a row misses): every mounting axis
and lever-arm axis within 3 sigma on >= 95 % of the drives, >= 95 % of the coefficients
within 3 sigma, no verdict fail.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from memscal.graph import SmootherConfig, calibrate, groups
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import IndependentConfig, simulate_independent

FLIPS = {"flip_a": (180.0, -7.0, 185.0), "flip_b": (3.0, -178.0, 92.0),
         "flip_c": (0.0, 180.0, 90.0)}
LEVER_TRUE = (0.4, -0.3, 0.9)
ROWS = (*FLIPS, "bias_mounting", "lever")


def _one(row: str, seed: int, driving: float) -> dict:
    kw: dict = {"seed": seed, "driving_s": driving, "stationary_s": 60.0}
    est = "all"
    if row in FLIPS:
        kw.update(mounting_rpy_deg=FLIPS[row], declared_mounting_rpy_deg=(0.0, 0.0, 0.0))
    elif row == "bias_mounting":
        kw.update(profile="bias-only", mounting_rpy_deg=FLIPS["flip_b"],
                  declared_mounting_rpy_deg=(0.0, 0.0, 0.0))
        est = "bias,mounting,drift"
    else:
        kw.update(lever_arm_m=LEVER_TRUE,
                  declared_lever_arm_m=(LEVER_TRUE[0] + 0.5, *LEVER_TRUE[1:]))
    sim = simulate_independent(IndependentConfig(**kw))
    t0 = time.perf_counter()
    res = calibrate(sim.log, SmootherConfig(estimate_groups=groups.parse_groups(est)))
    elapsed = time.perf_counter() - t0
    cmp = compare_with_truth(res, sim.truth)
    out = {"row": row, "seed": seed, "within": cmp["within_3_sigma"],
           "coefficients": cmp["coefficients"], "nees": cmp["nees"],
           "verdict": res.report["quality"]["verdict"], "time_s": elapsed}
    if cmp["mounting"] is not None:
        out["mount_z_max"] = float(np.max(np.abs(cmp["mounting"]["error_sigma"])))
        out["mount_sigma_deg"] = res.report["mounting"]["sigma_deg"]
        out["mount_error_deg"] = cmp["mounting"]["error_deg"]
    la = res.report["lever_arm"]
    if la.get("estimated"):
        err = np.asarray(la["lever_arm_m"]) - np.asarray(sim.log.metadata.lever_arm_m
                                                         if row != "lever" else LEVER_TRUE)
        out["lever_z_max"] = float(np.max(np.abs(err / np.asarray(la["sigma_m"]))))
        out["lever_sigma_m"] = la["sigma_m"]
        out["lever_error_m"] = err.tolist()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--driving", type=float, default=600.0, help="driving time, s")
    p.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", help="write every drive's result here (JSON lines)")
    args = p.parse_args(argv)
    jobs = [(r, s) for r in args.rows for s in args.seeds]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = [pool.submit(_one, r, s, args.driving) for r, s in jobs]
        runs = []
        for i, f in enumerate(futs):
            r = f.result()
            runs.append(r)
            extra = "".join(f" {k} {r[k]:.2f}" for k in ("mount_z_max", "lever_z_max") if k in r)
            print(f"[{i + 1}/{len(jobs)}] {r['row']} seed {r['seed']}: {r['within']}/"
                  f"{r['coefficients']}{extra} {r['verdict']} ({r['time_s']:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            for r in runs:
                fh.write(json.dumps(r) + "\n")
    ok = True
    print(f"\n{'row':<14} {'drives':>6} {'min within':>10} {'z<=3 mount':>10} {'z<=3 arm':>9} "
          f"{'sigma deg':>10} {'sigma arm m':>11} {'verdicts':>16} {'time s':>7}  bound")
    for row in args.rows:
        rs = [r for r in runs if r["row"] == row]
        within = sum(r["within"] for r in rs) / sum(r["coefficients"] for r in rs)
        mz = [r["mount_z_max"] <= 3.0 for r in rs if "mount_z_max" in r]
        lz = [r["lever_z_max"] <= 3.0 for r in rs if "lever_z_max" in r]
        verdicts = ",".join(sorted({r["verdict"] for r in rs}))
        s_deg = np.mean([np.max(r["mount_sigma_deg"]) for r in rs if "mount_sigma_deg" in r]
                        or [np.nan])
        s_arm = np.mean([np.max(r["lever_sigma_m"]) for r in rs if "lever_sigma_m" in r]
                        or [np.nan])
        good = (within >= 0.95 and "fail" not in verdicts
                and (not mz or np.mean(mz) >= 0.95) and (row != "lever" or
                                                         (lz and np.mean(lz) >= 0.95)))
        ok &= bool(good)
        print(f"{row:<14} {len(rs):>6} {min(r['within'] for r in rs):>7}/{rs[0]['coefficients']:<2}"
              f" {sum(mz):>6}/{len(mz):<3} {sum(lz):>5}/{len(lz):<3} {s_deg:>10.4f} "
              f"{s_arm:>11.4f} {verdicts:>16} {np.mean([r['time_s'] for r in rs]):>7.1f}  "
              f"{'ok' if good else 'MISS'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
