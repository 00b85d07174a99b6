"""``memscal calibrate``: dynamic calibration of a log by the factor-graph smoother."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from memscal.cli.fit_lines import fit_lines
from memscal.cli.input_options import (
    add_factory_option,
    add_noise_option,
    add_truth_option,
    load_inputs,
)
from memscal.cli.tuning_options import add_tuning_options, tuning_options
from memscal.coefficients import save_coefficients
from memscal.graph.config import SmootherConfig, tuning_fields
from memscal.progress import Progress


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="estimate the MEMS coefficients from a drive (factor-graph smoother)",
        description=(
            "Dynamic calibration (the paper's second level) by a GTSAM factor graph: MEMS "
            "preintegration factors between keyframes tied to the reference attitude, "
            "velocity and position and to the angle/velocity increment observations, with "
            "per-keyframe bias, Gauss-Markov drift and global bias/scale/misalignment "
            "variables; eliminated chunk by chunk (QR) while the log streams in, then "
            "relinearized fully. Writes "
            "a coefficients file (docs/coefficients.md) with sigmas, observability, "
            "identified drift models, residuals and solver information."))
    p.add_argument("log", metavar="LOG.mcap", help="calibration log")
    p.add_argument("--out", required=True, metavar="RESULT.json", help="coefficients to write")
    add_factory_option(p)
    add_noise_option(p)
    p.add_argument("--keyframe-dt", type=float, default=1.0, metavar="S",
                   help="keyframe interval, s (default 1)")
    p.add_argument("--chunk", type=int, default=100, metavar="N",
                   help="keyframes per chunk: the elimination step while streaming and in "
                        "the final passes, and a partial estimate (default 100)")
    p.add_argument("--no-increments", action="store_true",
                   help="leave out the angle/velocity increment factors (Z_Theta, Z_Va)")
    att = p.add_mutually_exclusive_group()
    att.add_argument("--attitude", action="store_true",
                     help="use the reference attitude also when the log has reference IMU "
                          "increments (by default only without them: the reference computes "
                          "its attitude from that same IMU)")
    att.add_argument("--no-attitude", action="store_true",
                     help="leave out the reference attitude also without reference IMU data")
    p.add_argument("--no-velocity", action="store_true", help="leave out reference velocity")
    p.add_argument("--no-position", action="store_true", help="leave out reference position")
    p.add_argument("--standstill", action="store_true",
                   help="use the stretches where the car stands still (reference speed < "
                        "0.05 m/s, no turn): their keyframes share one heading and have zero "
                        "velocity. Only for a car that stood undisturbed: a turn of 0.1 mrad "
                        "at rest moves the z-gyro bias by ~0.08 deg/h (docs/smoother.md)")
    p.add_argument("--no-time-offset", action="store_true",
                   help="hold the MEMS time offset at the log's declared value instead of "
                        "estimating it on top (docs/timing.md)")
    p.add_argument("--stamps-as-logged", action="store_true",
                   help="use the IMU stamps as logged, not regularized against the sample "
                        "counter (docs/timing.md)")
    add_tuning_options(p)
    p.add_argument("--solver", choices=("qr", "lm"), default="qr",
                   help="solver of the final relinearization passes: qr (default; Gauss-"
                        "Newton, each step a QR elimination chunk by chunk, one chunk's "
                        "linearization held at a time) or lm (Levenberg-Marquardt on the "
                        "whole graph, for verification)")
    add_truth_option(p)
    p.add_argument("--report", metavar="OUT.png",
                   help="plot: estimates with 3-sigma while streaming, drift series, dS")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 3 unless the fit's verdict (report.quality, "
                        "docs/smoother.md) is pass; the coefficients file is written anyway")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.graph import calibrate_file
    from memscal.graph.result import compare_with_truth

    cfg = SmootherConfig(keyframe_dt_s=args.keyframe_dt, chunk_keyframes=args.chunk,
                         use_increments=not args.no_increments,
                         use_attitude=(True if args.attitude else False if args.no_attitude
                                       else None),
                         use_velocity=not args.no_velocity,
                         use_position=not args.no_position,
                         use_standstill=args.standstill, final_solver=args.solver,
                         estimate_time_offset=not args.no_time_offset,
                         regularize_stamps=not args.stamps_as_logged,
                         **tuning_fields(tuning_options(args)))
    factory, noise, truth = load_inputs(args)
    bar = Progress("calibrate", enabled=not args.quiet)
    t0 = time.perf_counter()
    result = calibrate_file(args.log, cfg, factory, noise=noise,
                            progress=lambda phase, frac, est: bar(phase, frac))
    elapsed = time.perf_counter() - t0
    result.coefficients.report = dict(result.report)
    result.coefficients.report["run_time_s"] = elapsed
    result.coefficients.report["log"] = str(args.log)
    if truth is not None:
        result.coefficients.report["truth_comparison"] = compare_with_truth(result, truth)
    save_coefficients(result.coefficients, args.out)
    bar("done", 1.0)
    if args.report:
        from memscal.graph.report import plot_calibration
        from memscal.io.reader import read_log

        plot_calibration(result, read_log(args.log), args.report, truth=truth,
                         factory=factory)
    _print_summary(result, truth, elapsed, args)
    verdict = result.report["quality"]["verdict"]
    if args.strict and verdict != "pass":
        print(f"memscal calibrate: --strict: the fit's verdict is {verdict}, not pass",
              file=sys.stderr)
        return 3
    return 0


def _print_summary(result, truth, elapsed, args) -> None:
    from memscal.graph import factors as fx
    from memscal.units import DEG_H, MG

    c, s = result.calibration, result.sigma
    print(f"calibrated {args.log} in {elapsed:.1f} s -> {args.out}")
    print(f"gyro bias, deg/h:   {np.array2string(c[fx.SL_BG] / DEG_H, precision=4)}"
          f" +- {np.array2string(s[fx.SL_BG] / DEG_H, precision=4)}")
    print(f"accel bias, mg:     {np.array2string(c[fx.SL_BA] / MG, precision=4)}"
          f" +- {np.array2string(s[fx.SL_BA] / MG, precision=4)}")
    print("gyro matrix, ppm / urad (diagonal scale, off-diagonal misalignment):")
    print(np.array2string(c[fx.SL_KG].reshape(3, 3) * 1e6, precision=1))
    print("accel matrix, ppm / urad:")
    print(np.array2string(c[fx.SL_KA].reshape(3, 3) * 1e6, precision=1))
    obs, est = result.report["observability"], result.report["estimated"]
    held = set(est["held_at_prior"])
    weak = [n for n in obs["poorly_determined"] if n not in held]
    print(f"poorly determined (posterior/prior sigma > 0.5): {', '.join(weak) or 'none'}")
    if held:
        print(f"held at the prior (not estimated): {', '.join(est['held_at_prior'])}; the "
              "sigmas above are conditional on them")
    for pair in obs["correlated_pairs"]:
        if pair["matrix"] not in held:
            print(f"not separable by this drive: {pair['bias']} and {pair['matrix']} "
                  f"(correlation {pair['correlation']:+.3f}; --auto-hold holds the matrix "
                  "element)")
    ss = result.report["standstill"]
    if ss["used"]:
        print(f"standstill: {ss['stretches']} stretches at rest, {ss['seconds']:.0f} s")
        for a, b in ss["inconsistent_stretches"]:
            print(f"warning: the car moved while at rest from {a:.1f} s to {b:.1f} s (chi2 "
                  f"per dimension > {ss['chi2_limit']:g}); calibrate again without --standstill")
    for line in fit_lines(result.report):
        print(line)
    if truth is not None:
        cmp = result.coefficients.report["truth_comparison"]
        print(f"against truth: {cmp['within_3_sigma']}/{cmp['coefficients']} within 3 sigma, "
              f"NEES {cmp['nees']:.1f} (24 dof)")
    if args.report:
        print(f"report: {args.report}")
    print(json.dumps({"out": args.out, "run_time_s": round(elapsed, 2)}))
