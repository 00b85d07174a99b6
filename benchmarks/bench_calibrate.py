"""Benchmark: the smoother from a log file to RESULT.json, time and peak memory, for drives
of several lengths (each in its own process, so peak RSS is that run's own).

    python benchmarks/bench_calibrate.py [--hours 0.1667 1 4 24] [--profile gkv10-bench]

For each length: simulate and write the log in a process of its own (not timed; a 24-h
drive takes ~4 min and ~10 GB there), then in a fresh process run exactly what ``memscal
calibrate`` runs (streaming read, chunked elimination, relinearization, write the
coefficients file) and report wall time, peak RSS, and the solver's phase timings. Exits
non-zero if a drive of a length with a target (TARGETS: 1 h <= 4.5 s and 0.8 GB, 4 h <= 18 s
and 1.2 GB, 24 h <= 2 GB and, where 1 h ran too, <= 1.1 x 24 x its time) misses it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

# Peak RSS is the child's own (memscal.resources.peak_rss_mb): ru_maxrss carries the
# parent's resident size over the exec (it read 0.64 and 1.67 GB for 1-h and 4-h runs that
# peaked at 0.48 and 1.14 GB while this process held the simulated drive; the drive is now
# simulated in a process of its own as well).
CHILD = r"""
import json, sys, time
from memscal.cli.main import main
from memscal.resources import peak_rss_mb
t0 = time.perf_counter()
rc = main(["calibrate", sys.argv[1], "--out", sys.argv[2], "--quiet"])
wall = time.perf_counter() - t0
doc = json.load(open(sys.argv[2]))
print("BENCH " + json.dumps({"rc": rc, "wall_s": wall, "peak_rss_mb": peak_rss_mb(),
      "timings_s": doc["report"]["solver"]["timings_s"],
      "keyframes": doc["report"]["solver"]["keyframes"],
      "outer_iterations": len(doc["report"]["solver"]["outer_iterations"])}))
"""


SIMULATE = r"""
import sys
from memscal.io.writer import write_log
from memscal.sim.drive import SimConfig, simulate
write_log(sys.argv[1], simulate(SimConfig(profile=sys.argv[2], driving_s=float(sys.argv[3]),
                                          stationary_s=float(sys.argv[4]))).log)
"""

#: Driving hours -> (wall s, peak RSS MB) that the run must stay within; a wall of None is
#: 1.1 x hours x the 1-h run's (linear in the drive's length), where that ran.
TARGETS = {1.0: (4.5, 800.0), 4.0: (18.0, 1200.0), 24.0: (None, 2000.0)}


def _simulate(path: Path, profile: str, driving_s: float, stationary_s: float = 740.0
              ) -> None:
    subprocess.run([sys.executable, "-c", SIMULATE, str(path), profile, str(driving_s),
                    str(stationary_s)], check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, nargs="+", default=[1 / 6, 1.0, 4.0],
                    help="driving hours (after the 740 s stationary part)")
    ap.add_argument("--profile", default="gkv10-bench")
    args = ap.parse_args()
    rows = []
    met = {}
    with tempfile.TemporaryDirectory() as tmp:
        # warm the numba caches once so no run pays compilation
        warm = Path(tmp) / "warm.mcap"
        _simulate(warm, args.profile, 30.0, 30.0)
        subprocess.run([sys.executable, "-c", CHILD, str(warm), str(Path(tmp) / "w.json")],
                       check=True, capture_output=True)
        for hours in args.hours:
            log = Path(tmp) / f"drive_{hours:g}h.mcap"
            _simulate(log, args.profile, 3600.0 * hours)
            out = subprocess.run([sys.executable, "-c", CHILD, str(log),
                                  str(Path(tmp) / "r.json")], capture_output=True, text=True)
            line = [ln for ln in out.stdout.splitlines() if ln.startswith("BENCH ")]
            if out.returncode or not line:
                print(out.stderr, file=sys.stderr)
                return 1
            res = json.loads(line[0][6:])
            res.update({"driving_h": round(hours, 4), "log_mb": round(log.stat().st_size / 1e6,
                                                                       1)})
            rows.append(res)
            log.unlink()
            target = TARGETS.get(round(hours, 4))
            if target is not None:
                wall = target[0]
                one_h = next((r["wall_s"] for r in rows if r["driving_h"] == 1.0), None)
                if wall is None and one_h is not None:
                    wall = 1.1 * hours * one_h
                res["target"] = {"wall_s": wall, "peak_rss_mb": target[1]}
                met[f"{hours:g} h"] = ((wall is None or res["wall_s"] <= wall)
                                       and res["peak_rss_mb"] <= target[1])
            print(json.dumps(res), flush=True)
    print(json.dumps({"targets_met": met}))
    return 0 if all(met.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
