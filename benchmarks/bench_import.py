"""Benchmark of the importers on a simulated drive: export it to a ROS 2 bag, i2Nav text and
CSV, import each back (in a fresh process, to measure its own peak memory) and check the
result against the original.

    python benchmarks/bench_import.py [--driving-s S] [--out DIR]

Prints per format: export time, file size, import time (and us per message for ROS 2), peak
RSS of the import process, and the largest difference to the original MEMS increments.
Default: a 1-hour drive (200 Hz MEMS: 720k Imu messages, 100 Hz reference IMU, Odometry and
NavSatFix, 5 Hz GNSS), which takes a few minutes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from memscal.importers.csv_import import export_csv
from memscal.importers.i2nav import export_i2nav
from memscal.importers.ros2 import export_ros2
from memscal.io.reader import read_log
from memscal.sim.drive import SimConfig, simulate

# the child's own peak (memscal.resources): ru_maxrss would carry this parent's, which holds
# the simulated drive, over the exec
_CHILD = r"""
import json, sys, time
from memscal.cli.main import main
from memscal.resources import peak_rss_mb
t0 = time.perf_counter()
code = main(sys.argv[1:])
print(json.dumps({"code": code, "seconds": time.perf_counter() - t0,
                  "peak_rss_mb": peak_rss_mb()}))
"""


def _import(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, "import", *args, "--quiet"],
                         capture_output=True, text=True, check=False)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _size_mb(*paths) -> float:
    return sum(Path(p).stat().st_size for p in paths) / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--driving-s", type=float, default=3600.0)
    ap.add_argument("--out", type=Path, help="keep the files here (default: a temp dir)")
    a = ap.parse_args()
    work = a.out or Path(tempfile.mkdtemp(prefix="memscal-bench-import-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log = simulate(SimConfig(profile="gkv10-bench", seed=3, driving_s=a.driving_s,
                             stationary_s=60.0)).log
    print(f"simulated {a.driving_s:.0f} s drive + 60 s stationary: {len(log.mems)} MEMS samples "
          f"({time.perf_counter() - t0:.1f} s)")
    rows = []

    def report(name, export_s, size, res, out, messages=None):
        back = read_log(out)
        err = float(np.max(np.abs(back.mems.dtheta_rad - log.mems.dtheta_rad)))
        per = f", {res['seconds'] / messages * 1e6:.1f} us/message" if messages else ""
        print(f"{name:<5} export {export_s:6.1f} s, {size:7.1f} MB; import {res['seconds']:6.1f} s"
              f"{per}, peak RSS {res['peak_rss_mb']:.0f} MB, exit {res['code']}, "
              f"max |d dtheta| {err:.2e} rad")
        rows.append(res["code"] == 0)

    bag = work / "drive_ros2.mcap"
    t = time.perf_counter()
    export_ros2(log, bag)
    export_s = time.perf_counter() - t
    n_msgs = len(log.mems) + len(log.reference_imu) + 2 * len(log.reference) + len(log.gnss)
    res = _import([
        "ros2", str(bag), "--out", str(work / "from_ros2.mcap"), "--mems-topic", "/imu/data",
        "--reference-fix-topic", "/reference/fix", "--reference-attitude-topic",
        "/reference/odom", "--reference-imu-topic", "/reference/imu", "--gnss-topic",
        "/gnss/fix", "--mems-rate-hz", "200", "--reference-imu-rate-hz", "100",
        "--time-base", "sim"])
    report("ros2", export_s, _size_mb(bag), res, work / "from_ros2.mcap", n_msgs)

    files = [work / "imu.txt", work / "truth.nav", work / "gnss.pos"]
    t = time.perf_counter()
    export_i2nav(log, *files)
    export_s = time.perf_counter() - t
    res = _import(["i2nav", *map(str, files), "--out", str(work / "from_i2nav.mcap"),
                   "--mems-rate-hz", "200"])
    report("i2nav", export_s, _size_mb(*files), res, work / "from_i2nav.mcap")

    files = [work / "mems.csv", work / "reference.csv"]
    t = time.perf_counter()
    export_csv(log, *files)
    export_s = time.perf_counter() - t
    res = _import(["csv", *map(str, files), "--out", str(work / "from_csv.mcap"),
                   "--gyro-unit", "rad", "--accel-unit", "m/s", "--mems-rate-hz", "200"])
    report("csv", export_s, _size_mb(*files), res, work / "from_csv.mcap")
    print(f"files in {work}")
    return 0 if all(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
