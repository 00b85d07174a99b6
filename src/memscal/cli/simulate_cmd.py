"""``memscal simulate``: a simulated calibration drive written as a calibration log."""

from __future__ import annotations

import argparse
import json

from memscal.cli.input_options import vec3
from memscal.coefficients import save_coefficients
from memscal.progress import Progress
from memscal.sim import profiles


def register(sub) -> None:
    # argparse formats help with %: a profile description with "1 %" must not break --help
    prof_help = "; ".join(f"{k}: {p.description}" for k, p in profiles.PROFILES.items())
    prof_help = prof_help.replace("%", "%%")
    p = sub.add_parser(
        "simulate", help="simulate a car drive with a MEMS IMU beside a reference INS/GNSS",
        description=(
            "Simulate the paper's calibration drive: stationary alignment (default 740 s), then "
            "driving with turns both ways, accelerations, braking, hills and stops. Writes the "
            "MEMS IMU increments (through a sensor profile), the reference INS/GNSS solution "
            "with its own IMU, and GNSS fixes as one MCAP log; the unit's true coefficients go "
            "to --truth-out."))
    p.add_argument("--out", required=True, metavar="LOG.mcap", help="calibration log to write")
    p.add_argument("--truth-out", metavar="TRUTH.json",
                   help="write the unit's true coefficients (docs/coefficients.md)")
    p.add_argument("--profile", default="gkv10-bench", choices=sorted(profiles.PROFILES),
                   help=f"MEMS sensor profile (default gkv10-bench). {prof_help}")
    p.add_argument("--duration", type=float, default=3600.0, metavar="S",
                   help="driving time after the stationary part, s (default 3600)")
    p.add_argument("--stationary", type=float, default=740.0, metavar="S",
                   help="initial stationary (alignment) time, s (default 740, as in the paper)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--rate", type=float, default=200.0, metavar="HZ",
                   help="MEMS sample rate, Hz (default 200)")
    p.add_argument("--reference-rate", type=float, default=100.0, metavar="HZ",
                   help="reference solution and reference IMU rate, Hz; must divide --rate")
    p.add_argument("--gnss-rate", type=float, default=5.0, metavar="HZ",
                   help="GNSS fix rate, Hz (default 5); must divide --rate")
    p.add_argument("--lever-arm", type=vec3, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="MEMS position relative to the reference INS in its body axes FRD, m")
    p.add_argument("--start", type=vec3, default=(59.94, 30.31, 50.0), metavar="LAT,LON,H",
                   help="start latitude, longitude (deg) and ellipsoidal height (m)")
    p.add_argument("--serial", default="SIM-0001", help="unit serial number (default SIM-0001)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    ind = p.add_argument_group(
        "independent mode (--independent; docs/simulator.md)",
        "streams on separate clocks, any mounting, reference errors unlike the estimators' "
        "assumptions, outages. --rate and --reference-rate are the nominal rates.")
    ind.add_argument("--independent", action="store_true",
                     help="simulate with the independent mode (memscal.sim.independent)")
    ind.add_argument("--mems-phase", type=float, default=0.0, metavar="S",
                     help="MEMS sample instants after the reference's, s")
    ind.add_argument("--mems-ppm", type=float, default=0.0, metavar="PPM",
                     help="MEMS oscillator rate error, ppm")
    ind.add_argument("--mems-jitter", type=float, default=0.0, metavar="S",
                     help="white MEMS stamp jitter, 1-sigma, s")
    ind.add_argument("--mems-delay", type=float, default=0.0, metavar="S",
                     help="constant MEMS stamp delay, s (the log declares its offset unless "
                          "--declare-offset says otherwise)")
    ind.add_argument("--declare-offset", default="true", metavar="true|false|S",
                     help="what the log declares as mems_time_offset_s: the true one, none, "
                          "or this value in s")
    ind.add_argument("--no-counter", action="store_true", help="no MEMS sample counter")
    ind.add_argument("--mounting", type=vec3, default=(0.0, 0.0, 0.0), metavar="R,P,Y",
                     help="true MEMS mounting roll, pitch, yaw to the reference body, deg")
    ind.add_argument("--declared-mounting", type=vec3, metavar="R,P,Y",
                     help="mounting the log declares, deg (default: the true one)")
    ind.add_argument("--declared-lever-arm", type=vec3, metavar="X,Y,Z",
                     help="lever arm the log declares, m (default: the true one)")
    ind.add_argument("--no-reference-imu", action="store_true",
                     help="the log has no reference IMU stream")
    ind.add_argument("--reference-errors", choices=("gauss-markov", "white"),
                     default="gauss-markov", help="true reference error processes")
    ind.add_argument("--reference-taus", type=vec3, metavar="POS,VEL,ATT",
                     help="Gauss-Markov correlation times of the reference errors, s "
                          "(default 300,60,300)")
    ind.add_argument("--reference-sigma-scale", type=float, default=1.0, metavar="X",
                     help="true reference error sigmas times X")
    ind.add_argument("--reported-scale", type=float, default=1.0, metavar="X",
                     help="the log reports the true sigmas times X")
    ind.add_argument("--outage", action="append", type=_span, default=[], metavar="START:LEN",
                     help="reference outage (its solution and IMU), s; repeatable")
    ind.add_argument("--mems-dropout", action="append", type=_span, default=[],
                     metavar="START:LEN", help="MEMS samples lost, s; repeatable")
    p.set_defaults(func=run)


def _span(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError("expected START:LENGTH in seconds, e.g. 400:30"
                                         ) from None
    return a, b


def _independent_config(args):
    from memscal.sim.independent import IndependentConfig, ReferenceErrors, StreamTiming

    declare = {"true": True, "false": False}.get(args.declare_offset.lower())
    if declare is None:
        try:
            declare = float(args.declare_offset)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--declare-offset: {args.declare_offset!r} is not true, false or a number"
            ) from None
    if args.reference_errors == "white":
        s = args.reference_sigma_scale
        errors = ReferenceErrors.white(0.05 * s, 0.01 * s, 8.7266e-5 * s, args.reported_scale)
    else:
        taus = args.reference_taus or (None, None, None)
        errors = ReferenceErrors.gauss_markov(*taus, sigma_scale=args.reference_sigma_scale,
                                              reported_scale=args.reported_scale)
    return IndependentConfig(
        profile=args.profile, seed=args.seed, driving_s=args.duration,
        stationary_s=args.stationary, lat0_deg=args.start[0], lon0_deg=args.start[1],
        height0_m=args.start[2],
        mems=StreamTiming(args.rate, args.mems_phase, args.mems_ppm, args.mems_jitter,
                          args.mems_delay),
        mems_counter=not args.no_counter, declare_mems_offset=declare,
        reference_rate_hz=args.reference_rate,
        reference_imu=None if args.no_reference_imu else StreamTiming(args.reference_rate),
        gnss_rate_hz=args.gnss_rate, mounting_rpy_deg=args.mounting,
        declared_mounting_rpy_deg=args.declared_mounting, lever_arm_m=args.lever_arm,
        declared_lever_arm_m=args.declared_lever_arm, reference_errors=errors,
        reference_outages=tuple(args.outage), reference_imu_outages=tuple(args.outage),
        mems_dropouts=tuple(args.mems_dropout), unit_serial=args.serial)


def run(args) -> int:
    from memscal.io.writer import write_log
    from memscal.sim.drive import SimConfig, simulate  # numba kernels: only when simulating

    cfg = SimConfig(profile=args.profile, seed=args.seed, driving_s=args.duration,
                    stationary_s=args.stationary, mems_rate_hz=args.rate,
                    reference_rate_hz=args.reference_rate,
                    reference_imu_rate_hz=args.reference_rate, gnss_rate_hz=args.gnss_rate,
                    lat0_deg=args.start[0], lon0_deg=args.start[1], height0_m=args.start[2],
                    lever_arm_m=args.lever_arm, unit_serial=args.serial)
    progress = Progress("simulate", enabled=not args.quiet)
    try:
        if args.independent:
            from memscal.sim.independent import simulate_independent

            result = simulate_independent(_independent_config(args),
                                          progress=lambda ph, f: progress(ph, 0.9 * f))
        else:
            result = simulate(cfg, progress=lambda ph, f: progress(ph, 0.9 * f))
    except (ValueError, argparse.ArgumentTypeError) as exc:
        from memscal.errors import MemscalError

        raise MemscalError(str(exc)) from None
    progress("writing", 0.9)
    write_log(args.out, result.log)
    if args.truth_out:
        save_coefficients(result.truth, args.truth_out)
    progress("done", 1.0)
    log = result.log
    print(json.dumps({
        "log": args.out, "truth": args.truth_out, "profile": args.profile, "seed": args.seed,
        "duration_s": float(log.mems.time_s[-1] - log.mems.time_s[0]),
        "mems_samples": len(log.mems), "reference_samples": len(log.reference),
        "stationary_end_s": log.metadata.stationary_end_s,
        "timings_s": {k: round(v, 3) for k, v in result.timings_s.items()}}, indent=2))
    return 0
