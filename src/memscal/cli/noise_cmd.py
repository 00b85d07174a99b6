"""``memscal noise``: Allan deviation and noise model of a unit's static data."""

from __future__ import annotations

import json

from memscal.units import DEG_H, DEG_SQRT_H, M_S_SQRT_H, MG


def register(sub) -> None:
    p = sub.add_parser(
        "noise", help="Allan deviation and noise model (ARW/VRW, bias instability, RRW) of "
                      "static data",
        description=(
            "Noise analysis of a MEMS unit at rest: the overlapping Allan deviation of each "
            "gyro and accelerometer axis with 1-sigma confidence intervals, a fit of white "
            "noise (angle/velocity random walk), a first-order Gauss-Markov drift and rate "
            "random walk, and the bias-instability read-off (minimum / 0.664). LOG is a "
            "drive log (its MEMS channel; default span: the longest static span found in the "
            "MEMS data, with the reference's speed, minus a second at each end) "
            "or a bench log (default: its longest static segment). NOISE.json is SI; its "
            "noise_density and gauss_markov fields feed `memscal calibrate --noise` and "
            "`memscal ekf --noise` (docs/noise.md)."))
    p.add_argument("log", metavar="LOG", help="drive log (MCAP) or bench log (MCAP)")
    p.add_argument("--out", required=True, metavar="NOISE.json", help="noise file to write")
    p.add_argument("--plot", metavar="OUT.png", help="log-log Allan deviation plot")
    p.add_argument("--start", type=float, metavar="S", help="drive log: start of the static "
                   "span, s (default: that of the static span found, the longest or the one "
                   "holding --end)")
    p.add_argument("--end", type=float, metavar="S", help="drive log: end of the static span, "
                   "s (default: that of the static span found, the longest or the one "
                   "holding --start)")
    p.add_argument("--segment", metavar="NAME", help="bench log: static segment to analyse "
                   "(default: the longest)")
    p.add_argument("--coefficients-out", metavar="C.json",
                   help="also write the noise and drift models as a coefficients file (zero "
                        "biases and matrices, docs/coefficients.md), e.g. for `memscal bench "
                        "--drift`")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.noise.model import analyze_static, save_noise
    from memscal.noise.static import load_static_record
    from memscal.progress import Progress

    record = load_static_record(args.log, args.start, args.end, args.segment)
    model = analyze_static(record, Progress("noise", enabled=not (args.quiet or args.json)))
    save_noise(model, args.out)
    if args.coefficients_out:
        from memscal.coefficients import CoefficientSet, save_coefficients
        from memscal.noise.model import apply_noise, load_noise

        save_coefficients(apply_noise(CoefficientSet.zero(
            unit_serial=record.unit_serial, imu_model=record.imu_model, source_kind="user",
            source_detail=f"memscal noise of {record.origin}"), load_noise(args.out)),
            args.coefficients_out)
    if args.plot:
        from memscal.noise.plot import plot_allan

        plot_allan(model, args.plot)
    g, a = model.gyro, model.accel
    summary = {
        "data": record.origin, "span_s": [record.start_s, record.end_s],
        "duration_s": record.duration_s, "out": args.out, "plot": args.plot,
        "gyro_arw_deg_sqrt_h": (g.noise_density / DEG_SQRT_H).tolist(),
        "gyro_bias_instability_deg_h": [f.bias_instability / DEG_H for f in g.fits],
        "gyro_rrw_deg_h_sqrt_h": [f.rate_random_walk / DEG_H * 60.0 for f in g.fits],
        "accel_vrw_m_s_sqrt_h": (a.noise_density / M_S_SQRT_H).tolist(),
        "accel_bias_instability_mg": [f.bias_instability / MG for f in a.fits],
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"noise of {record.origin}, {record.start_s:.1f} .. {record.end_s:.1f} s "
          f"({record.duration_s:.0f} s at {1.0 / record.dt_s:g} Hz) -> {args.out}")

    def row(label, values, unit, bounds=None):
        cells = "  ".join(("<" if bounds is not None and b else " ") + f"{v:10.4g}"
                          for v, b in zip(values, bounds or [False] * 3, strict=True))
        print(f"  {label:<30} {cells}  {unit}")

    print(f"  {'':<30} {'x':>11}  {'y':>11}  {'z':>11}")
    row("gyro angle random walk", g.noise_density / DEG_SQRT_H, "deg/sqrt(h)")
    row("gyro bias instability", [f.bias_instability / DEG_H for f in g.fits], "deg/h",
        [f.bias_instability_is_bound for f in g.fits])
    row("gyro rate random walk", [f.rate_random_walk / DEG_H * 60.0 for f in g.fits],
        "deg/h/sqrt(h)")
    row("gyro drift sigma (GM)", g.gauss_markov.sigma / DEG_H, "deg/h")
    row("gyro drift tau (GM)", g.gauss_markov.tau_s, "s")
    row("accel velocity random walk", a.noise_density / M_S_SQRT_H, "m/s/sqrt(h)")
    row("accel bias instability", [f.bias_instability / MG for f in a.fits], "mg",
        [f.bias_instability_is_bound for f in a.fits])
    row("accel drift sigma (GM)", a.gauss_markov.sigma / MG, "mg")
    row("accel drift tau (GM)", a.gauss_markov.tau_s, "s")
    print("  drift models from: gyro " + ", ".join(g.gauss_markov_from) + "; accel "
          + ", ".join(a.gauss_markov_from) + "  (<: upper bound, the curve still falls)")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0
