"""``memscal compare``: the factor-graph smoother and the paper's Kalman filter side by side
on one log (and a user's own on-board estimates), with the free-inertial proof of each
coefficient set; writes COMPARE.json (SI units, docs/compare.md) and optionally an HTML
report with plots. Units: SI in the document; the printed table uses deg/h, mg and ppm.

Public names: register (adds the subcommand), run (its function), main (module entry point).
"""

from __future__ import annotations

import json

from memscal.cli.input_options import add_factory_option, add_truth_option, load_inputs
from memscal.errors import MemscalError


def register(sub) -> None:
    p = sub.add_parser(
        "compare", help="run the smoother and the Kalman filter on one log and compare them",
        description=(
            "Calibrate one log with both estimators, the factor-graph smoother (memscal "
            "calibrate) and the paper's error-state Kalman filter (memscal ekf), and compare "
            "them coefficient by coefficient: every gyro and accelerometer bias and every "
            "element of Kg and Ka with its 1-sigma, the difference of the two estimates in "
            "combined sigmas (smoother - filter) / sqrt(sf^2 + ss^2), and, with --truth, each "
            "estimate's error in units and in its own sigmas; summaries per group. Then each "
            "coefficient set (as logged, --factory, filter, smoother, truth, user) is proven "
            "by free-inertial navigation over the driving part: final and maximum circular "
            "error dS and the equivalent gyro drift. --ekf-estimates adds the estimates of "
            "your own on-board filter (a coefficients JSON file, a CSV time series or an "
            "MCAP file with a JSON channel /onboard/estimates; formats in docs/compare.md). "
            "Writes COMPARE.json in SI units and prints a table (deg/h, mg, ppm)."))
    p.add_argument("log", metavar="LOG.mcap", help="calibration log")
    p.add_argument("--out", "-o", required=True, metavar="COMPARE.json",
                   help="comparison document to write (docs/compare.md)")
    add_truth_option(p, "known true coefficients (simulation, memscal simulate --truth-out): "
                        "report every estimate's error")
    p.add_argument("--ekf-estimates", metavar="FILE",
                   help="your own filter's estimates: coefficients JSON, CSV series or MCAP "
                        "(JSON channel, see --estimates-topic); the last epoch is final")
    p.add_argument("--estimates-topic", default="/onboard/estimates", metavar="TOPIC",
                   help="MCAP topic of --ekf-estimates (default /onboard/estimates)")
    add_factory_option(p, "factory coefficients of raw data: prior of both estimators and "
                          "one more free-inertial set")
    p.add_argument("--report", metavar="OUT.html",
                   help="self-contained HTML report; its PNG plots are written next to it")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from memscal.compare import format_table, read_user_estimates, run_comparison, save_document
    from memscal.io.reader import read_log
    from memscal.progress import Progress

    # inputs are checked before the (long) estimators run
    factory, _, truth = load_inputs(args)
    user = (read_user_estimates(args.ekf_estimates, args.estimates_topic)
            if args.ekf_estimates else None)
    log = read_log(args.log)
    bar = Progress("compare", enabled=not args.quiet)
    inputs = {"log": str(args.log), "truth": args.truth, "factory": args.factory,
              "ekf_estimates": args.ekf_estimates,
              "estimates_topic": args.estimates_topic if args.ekf_estimates else None}
    cmp = run_comparison(log, truth=truth, factory=factory, user=user, progress=bar,
                         log_path=str(args.log), inputs=inputs)
    try:
        save_document(cmp.document, args.out)
    except OSError as exc:
        raise MemscalError(f"{args.out}: cannot write ({exc.strerror})") from None
    written = {"out": str(args.out)}
    if args.report:
        from memscal.compare.report import write_html

        try:
            paths = write_html(cmp.document, args.report)
        except OSError as exc:
            raise MemscalError(f"{args.report}: cannot write the report ({exc.strerror})"
                               ) from None
        written["report"] = paths["html"]
        written["plots"] = list(paths["png"].values())
    print(format_table(cmp.document))
    print(json.dumps(written))
    return 0
