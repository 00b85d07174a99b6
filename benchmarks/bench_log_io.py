"""Benchmark of the calibration-log I/O (memscal.io) on a synthetic drive.

    python benchmarks/bench_log_io.py [--hours H] [--out DIR]

Per hour: 720,000 MEMS samples (200 Hz, with temperature and counter), 360,000 reference
solutions (100 Hz, with all 1-sigma fields), 360,000 reference IMU samples (100 Hz) and
18,000 GNSS fixes (5 Hz). The arrays are synthetic (random walks with car-like magnitudes),
not from the simulator. Writes with write_log, reads with read_log, checks that every array
comes back bit for bit, validates with analyze_file, then reads once more in a fresh process
to measure the reader's own peak memory. Prints times, file size and peak RSS; exits 1 if
writing or reading takes longer than 2 s per hour of data or the data differ.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from memscal.io.reader import read_log
from memscal.io.records import (
    CalibrationLog,
    GnssFixes,
    ImuSamples,
    LogMetadata,
    ReferenceNav,
)
from memscal.io.validate import analyze_file
from memscal.io.writer import write_log
from memscal.resources import peak_rss_mb

TARGET_S_PER_HOUR = 2.0
T0 = 1.4e9  # GPS seconds


def _walk(rng, n: int, step: float, shape=()) -> np.ndarray:
    return np.cumsum(rng.normal(0.0, step, (n, *shape)), axis=0)


def _imu(rng, rate_hz: float, hours: float, offset_s: float) -> ImuSamples:
    n = round(3600 * hours * rate_hz)
    dt = 1.0 / rate_hz
    t = T0 + offset_s + np.arange(1, n + 1) * dt
    omega = 0.2 * np.tanh(_walk(rng, n, 0.01, (3,))) + rng.normal(0, 2e-3, (n, 3))
    gravity = np.array([0.0, 0.0, -9.81])  # FRD, level and at rest
    force = gravity + np.tanh(_walk(rng, n, 0.01, (3,))) + rng.normal(0, 0.05, (n, 3))
    return ImuSamples(t, omega * dt, force * dt, 25.0 + 0.01 * _walk(rng, n, 0.01),
                      (np.arange(n) + 123) % 2**32)


def synthetic_log(hours: float, seed: int = 1) -> CalibrationLog:
    rng = np.random.default_rng(seed)
    mems = _imu(rng, 200.0, hours, 0.0)
    ref_imu = _imu(rng, 100.0, hours, 0.002)
    m = round(3600 * hours * 100)
    tr = T0 + np.arange(m) / 100.0
    q = np.column_stack([np.ones(m), 0.01 * np.tanh(_walk(rng, m, 0.01, (3,)))])
    q /= np.linalg.norm(q, axis=1)[:, None]
    sig = np.abs(0.02 + 0.001 * _walk(rng, m, 0.01, (3,)))
    ref = ReferenceNav(tr, 0.9704 + 1e-7 * _walk(rng, m, 1.0), 0.6527 + 1e-7 * _walk(rng, m, 1.0),
                       150.0 + 0.01 * _walk(rng, m, 1.0), 10 * np.tanh(_walk(rng, m, 0.01, (3,))),
                       q, sig, sig / 2, sig / 100)
    k = round(3600 * hours * 5)
    tg = T0 + np.arange(k) / 5.0
    gnss = GnssFixes(tg, ref.lat_rad[::20][:k], ref.lon_rad[::20][:k], ref.height_m[::20][:k],
                     np.full((k, 3), 1.5), ref.vel_ned_m_s[::20][:k], np.full((k, 3), 0.1))
    meta = LogMetadata("BENCH-0001", "synthetic", 200.0, 100.0, 100.0, 5.0, time_base="gps",
                       source="benchmarks/bench_log_io.py", stationary_end_s=T0 + 740.0)
    return CalibrationLog(meta, mems, ref, ref_imu, gnss)


def _differences(a: CalibrationLog, b: CalibrationLog) -> list[str]:
    bad = []
    for name in ("mems", "reference", "reference_imu", "gnss"):
        x, y = getattr(a, name), getattr(b, name)
        for f in fields(x):
            u, v = getattr(x, f.name), getattr(y, f.name)
            if (u is None) != (v is None) or (u is not None and (
                    u.shape != v.shape or u.tobytes() != v.tobytes())):
                bad.append(f"{name}.{f.name}")
    return bad


def _read_only(path: str) -> None:
    t = time.perf_counter()
    log = read_log(path)
    print(json.dumps({"read_s": time.perf_counter() - t, "peak_rss_mb": peak_rss_mb(),
                      "samples": len(log.mems)}))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hours", type=float, default=1.0, help="drive length (default 1)")
    parser.add_argument("--out", type=Path, help="keep the log in this directory")
    parser.add_argument("--read-only", metavar="LOG", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.read_only:
        _read_only(args.read_only)
        return 0

    t = time.perf_counter()
    log = synthetic_log(args.hours)
    gen_s = time.perf_counter() - t
    rss_data = peak_rss_mb()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"bench_{args.hours:g}h.mcap"
        t = time.perf_counter()
        write_log(path, log)
        write_s = time.perf_counter() - t
        t = time.perf_counter()
        back = read_log(path)
        read_s = time.perf_counter() - t
        bad = _differences(log, back)
        del back
        t = time.perf_counter()
        report = analyze_file(path)
        validate_s = time.perf_counter() - t
        child = subprocess.run([sys.executable, __file__, "--read-only", str(path)],
                               capture_output=True, text=True, check=True)
        fresh = json.loads(child.stdout)
        size = path.stat().st_size

    raw_mb = sum(a.nbytes for r in (log.mems, log.reference, log.reference_imu, log.gnss)
                 for a in vars(r).values() if isinstance(a, np.ndarray)) / 1e6
    limit = TARGET_S_PER_HOUR * max(args.hours, 0.25)  # short runs: fixed costs dominate
    problems = [f"{name} took {s:.2f} s > {limit:.2f} s" for name, s in
                (("write", write_s), ("read", read_s)) if s > limit]
    problems += [f"read back differs: {', '.join(bad)}"] if bad else []
    problems += [f"validation: {f}" for f in report.findings if f.severity in ("fatal", "error")]
    print(f"synthetic drive {args.hours:g} h: {len(log.mems):,} MEMS, {len(log.reference):,} "
          f"reference, {len(log.reference_imu):,} reference IMU, {len(log.gnss):,} GNSS samples "
          f"({raw_mb:.0f} MB of arrays, generated in {gen_s:.1f} s)")
    print(f"write_log     {write_s:6.2f} s   (target < {limit:.1f} s)")
    print(f"read_log      {read_s:6.2f} s   (target < {limit:.1f} s), fresh process "
          f"{fresh['read_s']:.2f} s")
    print(f"analyze_file  {validate_s:6.2f} s   ({len(report.findings)} findings, exit code "
          f"{report.exit_code})")
    print(f"file size     {size / 1e6:6.1f} MB  ({100 * size / 1e6 / raw_mb:.0f} % of the arrays)")
    print(f"peak RSS      {peak_rss_mb():6.0f} MB  (benchmark process; {rss_data:.0f} MB after "
          f"generating the arrays); reader alone in a fresh process {fresh['peak_rss_mb']:.0f} MB")
    print(f"bit-identical {'yes' if not bad else 'NO'}")
    for p in problems:
        print(f"FAILED: {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
