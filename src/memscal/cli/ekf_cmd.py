"""``memscal ekf``: dynamic calibration of the MEMS unit with the paper's Kalman filter
(the baseline of the factor-graph smoother); writes a coefficients file (docs/ekf.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from memscal.cli.fit_lines import fit_lines
from memscal.cli.input_options import add_factory_option, add_noise_option, load_inputs
from memscal.coefficients import save_coefficients
from memscal.errors import MemscalError
from memscal.units import DEG_H, MG


def register(sub) -> None:
    p = sub.add_parser(
        "ekf", help="calibrate the MEMS unit with the error-state Kalman filter (baseline)",
        description=(
            "Estimate the MEMS unit's systematic gyro drifts and accelerometer biases, scale "
            "factors and axis skews (K matrices), with their sigmas, by the error-state "
            "extended Kalman filter of Chernodarov et al. (2022) in feedback mode: the MEMS "
            "strapdown solution is compared with the reference INS/GNSS every --update-dt "
            "seconds by position, velocity, angle-increment (Z_Theta) and velocity-increment "
            "(Z_Va) differences, each processed as gated scalar updates. The result is a "
            "coefficients file (docs/coefficients.md, source kind 'ekf') describing the "
            "errors that remain in the logged MEMS data; its report holds the gating "
            "statistics, run time and the final covariance of the calibration states. The "
            "prior comes from --factory, else the log's factory coefficients, else the "
            "defaults of docs/ekf.md."))
    p.add_argument("log", metavar="LOG.mcap", help="calibration log")
    p.add_argument("--out", "-o", required=True, metavar="RESULT.json",
                   help="coefficients file to write")
    add_factory_option(p)
    add_noise_option(p)
    p.add_argument("--update-dt", type=float, default=1.0, metavar="S",
                   help="update interval, s (default 1)")
    p.add_argument("--no-position", action="store_true", help="do not use Z_K (position)")
    p.add_argument("--no-velocity", action="store_true", help="do not use Z_V (velocity)")
    p.add_argument("--no-theta", action="store_true",
                   help="do not use Z_Theta (angle-increment differences)")
    p.add_argument("--no-va", action="store_true",
                   help="do not use Z_Va (velocity-increment differences)")
    p.add_argument("--reference-increments", choices=("auto", "imu", "derived"),
                   default="auto",
                   help="reference side of Z_Theta/Z_Va: the reference IMU ('imu'), the "
                        "reference attitude and velocity ('derived'), or 'auto' (IMU if the "
                        "log has one)")
    p.add_argument("--gate", type=float, default=5.0, metavar="SIGMA",
                   help="innovation gate per scalar, sigma (default 5)")
    p.add_argument("--history", metavar="OUT.npz",
                   help="write the time history of estimates and sigmas (every update)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--no-time-offset", action="store_true",
                   help="hold the MEMS time offset at the log's declared value instead of "
                        "estimating it (docs/timing.md)")
    p.add_argument("--stamps-as-logged", action="store_true",
                   help="use the IMU stamps as logged, not regularized against the sample "
                        "counter (docs/timing.md)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.ekf import EkfConfig, run_ekf
    from memscal.io.reader import read_log
    from memscal.progress import Progress

    if args.no_position and args.no_velocity and args.no_theta and args.no_va:
        raise MemscalError("all observation types are switched off; nothing to estimate from")
    factory, noise, _ = load_inputs(args)
    log = read_log(args.log)
    if noise is not None:
        from memscal.noise.model import with_noise_prior

        factory, log.metadata = with_noise_prior(factory, log.metadata, noise)
    cfg = EkfConfig(update_dt_s=args.update_dt, use_position=not args.no_position,
                    use_velocity=not args.no_velocity, use_theta=not args.no_theta,
                    use_va=not args.no_va, reference_increments=args.reference_increments,
                    gate_sigma=args.gate, estimate_time_offset=not args.no_time_offset,
                    regularize_stamps=not args.stamps_as_logged)
    result = run_ekf(log, cfg, factory=factory,
                     progress=Progress("ekf", enabled=not (args.quiet or args.json)))
    save_coefficients(result.coefficients, args.out)
    if args.history:
        result.history.save_npz(args.history)
    ek = result.report["ekf"]
    c = result.coefficients
    summary = {
        "log": str(args.log), "out": str(args.out), "history": args.history,
        "reference_increments": ek["reference_increments"], "prior": ek["prior_source"],
        "span_s": [ek["start_s"], ek["end_s"]], "updates": ek["update_epochs"],
        "run_time_s": round(ek["run_time_s"], 3),
        "gating": {k: {"accepted": v["accepted"], "rejected": v["rejected"],
                       "first_rejections_s": v["first_rejections_s"]}
                   for k, v in ek["gating"].items() if v["used"]},
        "gyro_bias_deg_h": (c.gyro.bias / DEG_H).tolist(),
        "gyro_bias_sigma_deg_h": (c.gyro.bias_sigma / DEG_H).tolist(),
        "accel_bias_mg": (c.accel.bias / MG).tolist(),
        "accel_bias_sigma_mg": (c.accel.bias_sigma / MG).tolist(),
        "quality": result.report["quality"],
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"EKF calibration of {args.log}: {ek['update_epochs']} updates over "
          f"{ek['end_s'] - ek['start_s']:.0f} s in {ek['run_time_s']:.1f} s "
          f"(reference increments: {ek['reference_increments']})")
    print(f"prior: {ek['prior_source']}")

    def row(label, v, s, unit, fmt="{:+9.4f}"):
        vals = "  ".join(f"{fmt.format(a)} ± {b:.4f}" for a, b in zip(v, s, strict=True))
        print(f"  {label:<18} {vals}  {unit}")

    row("gyro bias", c.gyro.bias / DEG_H, c.gyro.bias_sigma / DEG_H, "deg/h")
    row("gyro scale", np.diag(c.gyro.matrix) * 1e6, np.diag(c.gyro.matrix_sigma) * 1e6, "ppm",
        "{:+9.1f}")
    row("accel bias", c.accel.bias / MG, c.accel.bias_sigma / MG, "mg")
    row("accel scale", np.diag(c.accel.matrix) * 1e6, np.diag(c.accel.matrix_sigma) * 1e6,
        "ppm", "{:+9.1f}")
    print("gating (accepted / rejected scalars):")
    for k, v in ek["gating"].items():
        if not v["used"]:
            continue
        first = ", ".join(f"{t:.1f}" for t in v["first_rejections_s"][:5])
        print(f"  {k:<10} {v['accepted']:>8} / {v['rejected']:<6}"
              + (f" first rejected at t = {first} s" if first else ""))
    for line in fit_lines(result.report):
        print(line)
    print(f"coefficients: {Path(args.out)}" + (f"; history: {args.history}" if args.history
                                                else ""))
    return 0
