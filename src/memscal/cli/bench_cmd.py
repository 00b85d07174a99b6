"""``memscal bench``: factory bench calibration of a unit from a bench log (MCAP or CSV);
``memscal simulate-bench``: a simulated bench session written as a bench log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from memscal.errors import MemscalError
from memscal.units import DEG_H, MG

_TABLE_HELP = (
    "the bench's 1-sigma errors, used by --method filter: --table-rate-rel (relative rate "
    "error of a rate-table run), --table-rate-abs (deg/s), --table-angle (deg, per turn), "
    "--table-tilt (deg, per static position). memscal bench: if none is given, the values a "
    "bench log states in its metadata (extra.table_errors, as simulate-bench writes)")


def _add_table_args(p) -> None:
    g = p.add_argument_group("table errors", _TABLE_HELP)
    g.add_argument("--table-rate-rel", type=float, default=0.0, metavar="REL")
    g.add_argument("--table-rate-abs", type=float, default=0.0, metavar="DEG_S")
    g.add_argument("--table-angle", type=float, default=0.0, metavar="DEG")
    g.add_argument("--table-tilt", type=float, default=0.0, metavar="DEG")


def _table(args, session=None):
    """The --table-* options; if none is given, the table errors a bench log states in its
    metadata (extra.table_errors), else none."""
    from memscal.bench import TableErrors

    given = (args.table_rate_rel, args.table_rate_abs, args.table_angle, args.table_tilt)
    if session is not None and not any(given) and "table_errors" in session.extra:
        return TableErrors.from_json(session.extra["table_errors"],
                                     f"{args.log}: metadata extra.table_errors")
    return TableErrors(rate_sigma_rel=args.table_rate_rel,
                       rate_sigma_rad_s=np.deg2rad(args.table_rate_abs),
                       angle_sigma_rad=np.deg2rad(args.table_angle),
                       tilt_sigma_rad=np.deg2rad(args.table_tilt))


def register(sub) -> None:
    from memscal.bench import METHODS
    from memscal.sim import profiles
    from memscal.sim.bench import PROCEDURES

    p = sub.add_parser(
        "bench", help="factory bench calibration (static positions, turntable, Ferraris)",
        description=(
            "Estimate gyro and accelerometer biases, scale factors and misalignments with "
            "1-sigma from a bench session (docs/bench.md): static positions give the "
            "accelerometers (6/12/18/24 positions) and the gyro biases at the Earth rate, "
            "turntable runs or turns of known angle give the gyro scale factors and "
            "misalignments. LOG is a bench MCAP (memscal simulate-bench) or a CSV with "
            "gyr_x..gyr_z, acc_x..acc_z columns (imucal's format). Writes the shared "
            "coefficients schema (docs/coefficients.md)."))
    p.add_argument("log", metavar="LOG", help="bench log: .mcap or .csv")
    p.add_argument("--segments", metavar="S.json",
                   help="segment list (memscal or imucal layout); default: the list stored in "
                        "the MCAP log, else --detect")
    p.add_argument("--detect", action="store_true",
                   help="detect static positions and turns automatically")
    p.add_argument("--segments-out", metavar="S.json",
                   help="write the segments used (e.g. the detected ones, to check or edit)")
    p.add_argument("--out", required=True, metavar="FACTORY.json",
                   help="coefficients file to write")
    p.add_argument("--method", choices=METHODS, default="filter",
                   help="ls: least squares weighted by sensor noise (eq. 4); filter: "
                        "sequential generalized Kalman filter with the table errors (default); "
                        "ferraris: check the session is a Ferraris one, then least squares")
    _add_table_args(p)
    p.add_argument("--drift", metavar="NOISE.json",
                   help="coefficients file with Gauss-Markov drift sigmas (e.g. memscal noise "
                        "output): bounds the in-run drift in every segment, copied to --out")
    p.add_argument("--repeatability", choices=sorted(profiles.PROFILES), metavar="PROFILE",
                   help="add a profile's sigmas (turn-on to turn-on change, e.g. "
                        "gkv10-bench) to the written sigmas, for use as a drive prior")
    p.add_argument("--turn-angle", type=float, default=-360.0, metavar="DEG",
                   help="angle of an imucal x_rot/y_rot/z_rot turn (default -360, imucal)")
    csv = p.add_argument_group("CSV input")
    csv.add_argument("--lat", type=float, metavar="DEG", help="bench latitude, deg (required)")
    csv.add_argument("--height", type=float, default=0.0, metavar="M",
                     help="bench ellipsoidal height, m (default 0)")
    csv.add_argument("--rate", type=float, metavar="HZ",
                     help="sample rate, Hz, if the CSV has no time_s column")
    csv.add_argument("--gyro-unit", choices=("deg/s", "rad/s"), default="deg/s")
    csv.add_argument("--accel-unit", choices=("m/s^2", "g"), default="m/s^2")
    p.add_argument("--report", metavar="REPORT.json", help="write the per-segment diagnostics")
    p.add_argument("--plot", metavar="OUT.png", help="plot accel norms and turn angles")
    p.set_defaults(func=run)

    s = sub.add_parser(
        "simulate-bench", help="simulate a bench session of a unit (turntable or Ferraris)",
        description=(
            "Simulate a factory bench session of one unit drawn from a sensor profile: "
            "'turntable' = N static positions of known attitude then rate-table runs about "
            "each axis; 'ferraris' = 6 faces + 3 hand turns. Table errors are drawn per run. "
            "Writes a bench MCAP with its segment list, the truth and the segments JSON. "
            "With --drive-out also the calibration drive of the SAME unit (raw MEMS data, as "
            "memscal simulate writes it): the matched pair for memscal pipeline."))
    s.add_argument("--out", required=True, metavar="BENCH.mcap")
    s.add_argument("--truth-out", metavar="TRUTH.json",
                   help="the unit's true coefficients during the bench session")
    s.add_argument("--drive-out", metavar="DRIVE.mcap",
                   help="also simulate the unit's calibration drive (matched pair)")
    s.add_argument("--drive-truth-out", metavar="TRUTH.json",
                   help="the unit's true coefficients during the drive (bench + the "
                        "turn-on/bench-to-car change of --repeatability-profile)")
    s.add_argument("--duration", type=float, default=3600.0, metavar="S",
                   help="driving time of --drive-out after the stationary part (default 3600)")
    s.add_argument("--stationary", type=float, default=740.0, metavar="S",
                   help="stationary (alignment) time of --drive-out (default 740)")
    s.add_argument("--repeatability-profile", default="gkv10-bench",
                   choices=sorted(profiles.PROFILES),
                   help="the bench-to-drive change of the matched pair (default gkv10-bench)")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--segments-out", metavar="S.json", help="the segment list as JSON")
    s.add_argument("--profile", default="gkv10", choices=sorted(profiles.PROFILES),
                   help="sensor profile of the unit (default gkv10: raw)")
    s.add_argument("--procedure", default="turntable", choices=PROCEDURES)
    s.add_argument("--positions", type=int, default=6, choices=(6, 12, 18, 24),
                   help="static positions of the turntable procedure (default 6)")
    s.add_argument("--rates", default="5,20,100", metavar="DEG_S,...",
                   help="rate-table rates, deg/s, each run both ways (default 5,20,100)")
    s.add_argument("--rate-hz", type=float, default=200.0, help="sample rate (default 200)")
    s.add_argument("--lat", type=float, default=59.94, metavar="DEG")
    s.add_argument("--height", type=float, default=50.0, metavar="M")
    s.add_argument("--noise-static", type=float, default=0.0, metavar="S",
                   help="a rest of S seconds first, for memscal noise (Allan deviation)")
    s.add_argument("--table-readout", action="store_true",
                   help="log the table's angle (exact encoder) on /bench/table")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--serial", default="SIM-0001")
    _add_table_args(s)
    s.set_defaults(func=run_simulate)


def _read(args):
    from memscal.bench import read_bench_csv, read_bench_log

    path = Path(args.log)
    if path.suffix.lower() == ".csv":
        if args.lat is None:
            raise MemscalError(f"{path}: a CSV bench log needs the bench latitude (--lat DEG)")
        return read_bench_csv(path, lat_deg=args.lat, height_m=args.height, rate_hz=args.rate,
                              gyro_unit=args.gyro_unit, accel_unit=args.accel_unit), None
    return read_bench_log(path)


def run(args) -> int:
    from memscal.bench import (
        add_repeatability,
        calibrate_bench,
        detect_segments,
        load_segments,
        save_segments,
    )
    from memscal.coefficients import load_coefficients, save_coefficients
    from memscal.jsonfile import to_json_types, write_text_atomic

    session, stored = _read(args)
    if args.segments:
        segments = load_segments(args.segments, session.time_s, args.turn_angle)
    elif stored is not None and not args.detect:
        segments = stored
    else:
        segments = detect_segments(session)
    drift = load_coefficients(args.drift) if args.drift else None
    if args.segments_out:
        save_segments(segments, args.segments_out)
    table = _table(args, session)
    result = calibrate_bench(session, segments, method=args.method, table_errors=table,
                             drift=drift)
    coeffs = result.coefficients
    if args.repeatability:
        coeffs = add_repeatability(coeffs, args.repeatability)
    save_coefficients(coeffs, args.out)
    if args.report:
        write_text_atomic(args.report, json.dumps(to_json_types(
            {"summary": result.summary, "segments": result.segments}), indent=2) + "\n")
    if args.plot:
        from memscal.bench.plot import plot_bench

        plot_bench(result, args.plot, f"memscal bench {Path(args.log).name} ({args.method})")
    g, a = coeffs.gyro, coeffs.accel
    sm = result.summary
    print(json.dumps(to_json_types({
        "out": args.out, "method": args.method, "segments": len(segments),
        "table_errors": table.to_json() if args.method == "filter" else None,
        "gyro_bias_deg_h": g.bias / DEG_H, "gyro_bias_sigma_deg_h": g.bias_sigma / DEG_H,
        "gyro_scale_ppm": np.diag(g.matrix) * 1e6,
        "accel_bias_mg": a.bias / MG, "accel_bias_sigma_mg": a.bias_sigma / MG,
        "accel_scale_ppm": np.diag(a.matrix) * 1e6,
        "max_abs_norm_error_m_s2": sm["max_abs_norm_error_m_s2"],
        "max_abs_angle_error_deg": sm["max_abs_angle_error_deg"],
        "max_abs_transition_error_deg": sm["max_abs_transition_error_deg"],
        "gyro_chi2_per_dof": sm["gyro_chi2_per_dof"],
        "accel_chi2_per_dof": sm["accel_chi2_per_dof"]}), indent=2))
    return 0


def run_simulate(args) -> int:
    from memscal.bench import save_segments, write_bench_log
    from memscal.coefficients import save_coefficients
    from memscal.progress import Progress
    from memscal.sim import profiles
    from memscal.sim.bench import simulate_bench, simulate_matched_pair

    try:
        rates = tuple(float(x) for x in args.rates.split(","))
    except ValueError:
        raise MemscalError(f"--rates {args.rates!r}: expected comma-separated deg/s") from None
    options = dict(procedure=args.procedure, table_errors=_table(args), seed=args.seed,
                   positions=args.positions, rates_deg_s=rates,
                   noise_static_s=args.noise_static, table_readout=args.table_readout)
    pair = None
    try:
        if args.drive_out:
            progress = Progress("simulate-bench", enabled=not args.quiet)
            pair = simulate_matched_pair(
                profile=args.profile, drive_s=args.duration, stationary_s=args.stationary,
                repeatability_profile=args.repeatability_profile, mems_rate_hz=args.rate_hz,
                lat_deg=args.lat, height_m=args.height, unit_serial=args.serial,
                progress=lambda ph, f: progress(ph, 0.9 * f), **options)
            session, segments, truth = pair.bench, pair.segments, pair.truth_bench
        else:
            rng = np.random.default_rng(np.random.SeedSequence([args.seed, 1]))
            truth = profiles.draw_truth(profiles.PROFILES[args.profile], rng, args.serial)
            session, segments = simulate_bench(truth, rate_hz=args.rate_hz, lat_deg=args.lat,
                                               height_m=args.height, **options)
    except ValueError as exc:
        raise MemscalError(str(exc)) from None
    write_bench_log(args.out, session, segments)
    if args.truth_out:
        save_coefficients(truth, args.truth_out)
    if args.segments_out:
        save_segments(segments, args.segments_out)
    summary = {"log": args.out, "truth": args.truth_out, "segments": len(segments),
               "samples": len(session), "duration_s": len(session) / session.rate_hz,
               "procedure": args.procedure}
    if pair is not None:
        from memscal.io.writer import write_log

        progress("writing drive", 0.9)
        write_log(args.drive_out, pair.drive.log)
        if args.drive_truth_out:
            save_coefficients(pair.truth_drive, args.drive_truth_out)
        progress("done", 1.0)
        summary.update(drive=args.drive_out, drive_truth=args.drive_truth_out,
                       drive_s=float(pair.drive.log.mems.time_s[-1]))
    print(json.dumps(summary, indent=2))
    return 0
