"""``memscal pipeline``: bench -> dynamic calibration -> free-inertial verification."""

from __future__ import annotations

import json
from pathlib import Path

from memscal.cli.input_options import add_noise_option, add_truth_option, load_inputs


def register(sub) -> None:
    from memscal.sim import profiles

    p = sub.add_parser(
        "pipeline", help="both calibration levels and their proof: bench -> drive -> dS table",
        description=(
            "The paper's two-level calibration of one unit and its verification "
            "(docs/pipeline.md). 1) Bench: calibrate the bench session (memscal bench). "
            "2) Dynamic: calibrate the drive log of raw MEMS data by the factor-graph "
            "smoother, starting from the bench coefficients with sigmas grown by the unit's "
            "turn-on to turn-on change (--repeatability). 3) Verification: free-inertial "
            "navigation of the drive from the end of its stationary part with (1) no "
            "calibration, (2) bench only, (3) bench + dynamic, (4) bench + dynamic + the "
            "identified drift models; dS(t) in one plot, a table of final/max dS and the "
            "equivalent gyro drift (dS ~ R eps t). Writes into DIR: bench.json, "
            "dynamic_prior.json, dynamic.json (coefficients, docs/coefficients.md), ds.png, "
            "verification.json, report.md, report.html."))
    p.add_argument("--bench", required=True, metavar="BENCH.mcap",
                   help="bench log of the unit (docs/bench.md)")
    p.add_argument("--drive", required=True, metavar="DRIVE.mcap",
                   help="calibration drive log of the same unit, raw MEMS data "
                        "(docs/log-format.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--segments", metavar="S.json",
                   help="segment list of the bench session; default: the list stored in the "
                        "bench log, else detected automatically")
    p.add_argument("--bench-method", choices=("ls", "filter", "ferraris"), default="filter",
                   help="bench estimator (memscal bench --method; default filter)")
    p.add_argument("--repeatability", default="gkv10-bench", metavar="PROFILE",
                   choices=sorted(profiles.PROFILES),
                   help="sensor profile whose sigmas are the change of the unit between the "
                        "bench and the drive (default gkv10-bench: ~0.4 deg/h)")
    add_noise_option(p, "noise file (memscal noise): drift and noise models of both levels")
    add_truth_option(p, "true coefficients during the drive (simulation): a fifth dS curve")
    p.add_argument("--title", default=None, help="title of the plot and report")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.bench import detect_segments, load_segments, read_bench_log
    from memscal.io.reader import read_log
    from memscal.pipeline import run_pipeline, write_report
    from memscal.progress import Progress

    session, segments = read_bench_log(args.bench)
    if args.segments:
        segments = load_segments(args.segments, session.time_s)
    elif segments is None:
        segments = detect_segments(session)
    _, noise, truth = load_inputs(args)
    log = read_log(args.drive)
    result = run_pipeline(session, segments, log, bench_method=args.bench_method,
                          repeatability=args.repeatability, noise=noise, truth=truth,
                          progress=Progress("pipeline", enabled=not args.quiet))
    title = args.title or f"memscal pipeline, unit {log.metadata.unit_serial or '?'}"
    paths = write_report(result, args.out, title)
    rows = result.table()
    print(f"bench: {args.bench} ({len(segments)} segments, method {args.bench_method}); "
          f"drive: {args.drive}; free-inertial from t = {result.start_s:.0f} s for "
          f"{rows[0]['duration_s']:.0f} s")
    print(f"{'variant':<38} {'final dS, km':>12} {'max dS, km':>11} {'equiv. deg/h':>13}")
    for r in rows:
        print(f"{r['variant']:<38} {r['final_ds_m'] / 1e3:>12.3f} {r['max_ds_m'] / 1e3:>11.3f} "
              f"{r['equivalent_gyro_drift_deg_h']:>13.4f}")
    gain = rows[1]["max_ds_m"] / rows[2]["max_ds_m"]
    print(f"bench + dynamic reduced the maximum dS {gain:.1f}x against bench only "
          "(the paper: 6x)")
    print(json.dumps({k: str(Path(v)) for k, v in paths.items()}))
    return 0
