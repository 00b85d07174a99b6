"""The self-tuning options that ``memscal calibrate`` and ``memscal submit`` share: which
parameter groups are estimated, auto-holding, the reference-model adaptation and the drift
model's fit
(docs/smoother.md). They become job options (strings and booleans, as the service takes
them), which memscal.graph.config.tuning_fields turns into SmootherConfig fields.

Public names: add_tuning_options, tuning_options.
"""

from __future__ import annotations

import argparse

from memscal.cli.input_options import vec3
from memscal.graph.config import ADAPT_CHOICES
from memscal.vehicle import VEHICLES


def add_tuning_options(p) -> None:
    p.add_argument("--estimate", metavar="GROUPS",
                   help="estimate only these parameter groups, comma-separated, holding the "
                        "rest at the prior: bias, scale, misalignment, drift, time-offset, "
                        "mounting (the MEMS-to-reference rotation, any angle, kept out of the "
                        "matrices), lever-arm, or 'all'; e.g. bias,mounting for a transfer "
                        "alignment's model. Default: all but mounting and lever-arm (the "
                        "log's declared ones are used)")
    p.add_argument("--auto-hold", action="store_true",
                   help="hold the matrix element of every bias/matrix pair the drive cannot "
                        "separate (|correlation| > 0.95: on a car drive the accelerometer "
                        "biases against the gravity column) and solve again")
    p.add_argument("--adapt-reference", choices=tuple(ADAPT_CHOICES),
                   help="fit the reference's error model (white and Gauss-Markov parts per "
                        "family) to the residuals and solve again: auto (default) when the "
                        "data contradict the assumed model, always, or never")
    p.add_argument("--fit-drift", action=argparse.BooleanOptionalAction, default=None,
                   help="choose the MEMS drift model (Gauss-Markov sigma and tau per triad) "
                        "by maximum likelihood where the prior gives none (the default; "
                        "30-70 s more per hour of log), or keep the default guess "
                        "(--no-fit-drift; docs/smoother.md)")
    p.add_argument("--vehicle", choices=VEHICLES,
                   help="the unit rides in a car: non-holonomic constraints (no lateral or "
                        "vertical velocity at the no-slip point) at every keyframe; against "
                        "GNSS alone also the stops (zero velocity) and the MEMS-to-vehicle "
                        "mounting, found from the course over ground and estimated, reported "
                        "as roll/pitch/yaw (docs/gnss.md)")
    p.add_argument("--nhc-point-m", metavar="X,Y,Z", type=vec3,
                   help="with --vehicle: the no-slip point (the rear axle's centre) relative "
                        "to the reference point or GNSS antenna, vehicle axes FRD, m "
                        "(default: at the reference point)")


def tuning_options(args) -> dict:
    """The job options the flags give (only those set); unknown groups are refused here."""
    from memscal.graph.groups import parse_groups

    opts: dict = {}
    if args.estimate:
        parse_groups(args.estimate)
        opts["estimate_groups"] = args.estimate
    if args.auto_hold:
        opts["auto_hold"] = True
    if args.adapt_reference:
        opts["adapt_reference_errors"] = args.adapt_reference
    if getattr(args, "fit_drift", None) is not None:
        opts["adapt_drift"] = bool(args.fit_drift)
    if getattr(args, "vehicle", None):
        opts["vehicle"] = args.vehicle
    if getattr(args, "nhc_point_m", None):
        opts["nhc_point_m"] = list(args.nhc_point_m)
    return opts

