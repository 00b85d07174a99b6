"""Client verbs of the calibration service: ``memscal submit``, ``status``, ``fetch``,
``jobs``, ``units``, ``compare-remote``, ``cancel`` (memscal.service.client; API in
docs/api.md). Every verb takes ``--connect ENDPOINT`` (default tcp/127.0.0.1:7447)."""

from __future__ import annotations

import json
import time

from memscal.cli.input_options import add_factory_option, add_truth_option, load_inputs
from memscal.cli.tuning_options import add_tuning_options, tuning_options
from memscal.errors import MemscalError
from memscal.jsonfile import write_text_atomic
from memscal.progress import Progress
from memscal.quality import summary_lines
from memscal.service.config import DEFAULT_ENDPOINT


def _verb(sub, name: str, func, help: str, description: str, quiet: bool = False):
    """Add a client verb with the options every verb has (--connect, --zenoh-config,
    --timeout, and --quiet for verbs that follow a job)."""
    p = sub.add_parser(name, help=help, description=description)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"service or Zenoh router endpoint (repeatable; default "
                        f"{DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 client configuration (TLS certificates etc., deploy/)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="seconds to wait for each reply (default 60)")
    p.add_argument("--trust", metavar="FILE",
                   help="trust list of the instances whose signed answers are believed "
                        "(default $MEMSCAL_TRUST or ~/.config/memscal/trust.json; memscal "
                        "trust --help)")
    if quiet:
        p.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    p.set_defaults(func=func)
    return p


def register(sub) -> None:
    p = _verb(
        sub, "submit", run_submit, "upload a log to the service and submit a calibration job",
        "Upload LOG.mcap (checksummed 1 MiB chunks; an interrupted upload resumes where the "
        "service's disk ends; content already stored is not sent again) and submit a job for "
        "the unit SERIAL. The service validates the log first and rejects it with the "
        "validator's findings. --compare also runs the Kalman filter and makes a comparison "
        "report. With --wait, follow progress and print the coefficients.", quiet=True)
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--unit", required=True, metavar="SERIAL", help="unit serial number")
    p.add_argument("--wait", action="store_true", help="follow the job until it ends")
    p.add_argument("--out", metavar="C.json", help="with --wait: write the coefficients")
    p.add_argument("--compare", action="store_true",
                   help="smoother and filter: the job also makes a compare report")
    p.add_argument("--ekf-estimates", metavar="FILE",
                   help="your on-board filter's estimates (JSON/CSV/MCAP, docs/compare.md) "
                        "for the compare report (implies --compare)")
    add_factory_option(p)
    add_truth_option(p, "known true coefficients (simulation): the job's compare reports "
                        "the errors")
    p.add_argument("--keyframe-dt", type=float, metavar="S", help="keyframe interval, s")
    for name in ("increments", "attitude", "velocity", "position"):
        p.add_argument(f"--no-{name}", action="store_true",
                       help=f"leave out the reference {name} factors")
    p.add_argument("--attitude", action="store_true",
                   help="use the reference attitude also with reference IMU increments "
                        "(see memscal calibrate --help)")
    p.add_argument("--standstill", action="store_true",
                   help="use the stretches at rest (shared heading, zero velocity; see "
                        "memscal calibrate --help)")
    add_tuning_options(p)
    p.add_argument("--instance", metavar="ID", help="service instance (default least busy)")
    p.add_argument("--chunk-bytes", type=int, default=1 << 20, metavar="N",
                   help="upload chunk size (default 1 MiB)")

    p = _verb(sub, "status", run_status, "state and progress of a service job",
              "Print a job's state, phase, progress and latest partial estimate (SI, with "
              "1-sigma) as JSON.", quiet=True)
    p.add_argument("job", metavar="JOB")
    p.add_argument("--wait", action="store_true", help="follow the job until it ends")

    p = _verb(sub, "fetch", run_fetch, "fetch coefficients by unit serial (or job) from the "
              "service", "Fetch the latest coefficients of a unit (or of --job), or with "
              "--history the list of all its results.")
    p.add_argument("--unit", metavar="SERIAL")
    p.add_argument("--job", metavar="JOB")
    p.add_argument("--history", action="store_true", help="all results of the unit")
    p.add_argument("--out", metavar="C.json", help="write the coefficients document here")

    p = _verb(sub, "jobs", run_jobs, "list the service's jobs",
              "Jobs of every service instance, newest first.")
    p.add_argument("--state", choices=("queued", "running", "done", "failed", "cancelled"))
    p.add_argument("--unit", metavar="SERIAL")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--json", action="store_true", help="print JSON")

    _verb(sub, "units", run_units, "list the units the service has calibrated",
          "Units of every service instance with their latest job.")

    p = _verb(
        sub, "compare-remote", run_compare_remote,
        "the smoother-vs-filter comparison of a job's log, on the service",
        "Print the comparison (smoother vs the built-in Kalman filter, and your on-board "
        "estimates with --ekf-estimates) of the log of JOB. A compare job's own report is "
        "fetched; otherwise a compare job on the same log is submitted and followed.",
        quiet=True)
    p.add_argument("job", metavar="JOB")
    p.add_argument("--ekf-estimates", metavar="FILE", help="your on-board estimates")
    p.add_argument("--out", "-o", metavar="COMPARE.json", help="write the document")
    p.add_argument("--report", metavar="OUT.html", help="HTML report with plots")

    p = _verb(sub, "cancel", run_cancel, "cancel a queued or running service job",
              "Cancel a job: a queued job is dropped, a running job's worker is stopped.")
    p.add_argument("job", metavar="JOB")


def _client(args):
    from memscal.service.client import Client

    return Client(args.connect, args.zenoh_config, timeout_s=args.timeout,
                  instance=getattr(args, "instance", None), trust=args.trust)


def _options(args) -> dict:

    opts: dict = {}
    if args.keyframe_dt is not None:
        opts["keyframe_dt_s"] = args.keyframe_dt
    for name in ("increments", "attitude", "velocity", "position"):
        if getattr(args, f"no_{name}"):
            opts[f"use_{name}"] = False
    if args.attitude:
        if args.no_attitude:
            raise MemscalError("--attitude and --no-attitude exclude each other")
        opts["use_attitude"] = True
    if args.standstill:
        opts["use_standstill"] = True
    opts.update(tuning_options(args))
    factory, _, truth = load_inputs(args)
    if factory is not None:
        opts["factory"] = factory.to_json()
    if truth is not None:
        opts["truth"] = truth.to_json()
    return opts


def follow(client, job_id: str, quiet: bool) -> dict:
    """Follow a job with a progress bar; MemscalError unless it ended done."""
    bar = Progress(f"job {job_id}", enabled=not quiet)
    final = client.wait(job_id, progress=bar)
    if final["state"] != "done":
        raise MemscalError(f"job {job_id} {final['state']}: {final.get('error') or ''}")
    bar("done", 1.0)
    return final


def print_coefficients(doc: dict) -> None:
    """Biases of a coefficients document in deg/h and mg, with 1-sigma."""
    from memscal.units import DEG_H, MG

    g, a = doc["gyro"], doc["accel"]
    gs, as_ = g.get("bias_sigma") or [0.0] * 3, a.get("bias_sigma") or [0.0] * 3
    print("gyro bias, deg/h:  " + "  ".join(f"{b / DEG_H:+.4f}±{s / DEG_H:.4f}"
                                            for b, s in zip(g["bias"], gs, strict=True)))
    print("accel bias, mg:    " + "  ".join(f"{b / MG:+.4f}±{s / MG:.4f}"
                                            for b, s in zip(a["bias"], as_, strict=True)))
    quality = (doc.get("report") or {}).get("quality")
    if quality:
        for line in summary_lines(quality):
            print(line)


def _write_json(path: str, doc) -> None:
    try:
        write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    except OSError as exc:
        raise MemscalError(f"{path}: cannot write ({exc.strerror})") from None


def run_submit(args) -> int:
    opts = _options(args)
    kind = "compare" if (args.compare or args.ekf_estimates) else "calibrate"
    with _client(args) as c:
        t0 = time.perf_counter()
        bar = Progress("upload", enabled=not args.quiet)
        up = c.upload(args.log, "log", args.chunk_bytes, progress=bar)
        if up["resumed_from"]:
            print(f"resumed the upload at byte {up['resumed_from']}")
        for f in up.get("findings", []):
            print(f"{f['severity']}: {f['message']}")
        job = c.submit_stored(up["sha256"], args.unit, opts, kind, args.ekf_estimates,
                              instance=up["instance"])
        print(f"job {job['id']} queued on {job['instance']} (unit {args.unit}, log "
              f"{up['sha256'][:12]}, {up['size'] / 1e6:.1f} MB)")
        if not args.wait:
            print(json.dumps({"job": job["id"], "instance": job["instance"]}))
            return 0
        follow(c, job["id"], args.quiet)
        doc = c.result(job["id"])
        print(f"job {job['id']} done in {time.perf_counter() - t0:.1f} s")
        print_coefficients(doc)
        if args.out:
            _write_json(args.out, doc)
        print(json.dumps({"job": job["id"], "state": "done", "out": args.out}))
    return 0


def run_status(args) -> int:
    with _client(args) as c:
        if args.wait:
            follow(c, args.job, args.quiet)
        print(json.dumps(c.status(args.job), indent=2))
    return 0


def run_fetch(args) -> int:
    if not (args.unit or args.job) or (args.unit and args.job):
        raise MemscalError("fetch needs --unit SERIAL or --job JOB (one of them)")
    with _client(args) as c:
        if args.job:
            doc, about = c.result(args.job), {"job": args.job}
        elif args.history:
            rows = c.history(args.unit)
            for r in rows:
                when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(r["finished_s"]))
                print(f"{r['job']}  {when} UTC  {r['kind']:<9}  log {r['log_sha256'][:12]}  "
                      f"on {r['instance']}")
            if args.out:
                _write_json(args.out, rows)
            return 0
        else:
            latest = c.latest(args.unit)
            doc, about = latest["coefficients"], {"job": latest["job"]}
    print_coefficients(doc)
    if args.out:
        _write_json(args.out, doc)
    else:
        print(json.dumps(doc, indent=2))
    print(json.dumps({**about, "unit": doc["unit"]["serial"], "out": args.out}))
    return 0


def run_jobs(args) -> int:
    with _client(args) as c:
        rows = c.jobs(args.state, args.unit, args.limit)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'job':<17} {'unit':<16} {'kind':<9} {'state':<9} {'progress':>8}  created (UTC)")
    for j in rows:
        frac = f"{100 * (j['fraction'] or 0):.0f}%"
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(j["created_s"]))
        print(f"{j['id']:<17} {j['unit']:<16} {j['kind']:<9} {j['state']:<9} {frac:>8}  {when}"
              + (f"  {j['error']}" if j.get("error") else ""))
    return 0


def run_units(args) -> int:
    with _client(args) as c:
        rows = c.units()
    print(f"{'unit':<16} {'jobs':>5} {'done':>5}  latest job        instance")
    for u in rows:
        print(f"{u['unit']:<16} {u['jobs']:>5} {u['done'] or 0:>5}  "
              f"{u['latest_job'] or '-':<17} {u['instance']}")
    return 0


def run_compare_remote(args) -> int:
    from memscal.compare import format_table

    with _client(args) as c:
        job = c.status(args.job)
        doc = None
        if not args.ekf_estimates and job["kind"] == "compare":
            if job["state"] != "done":
                follow(c, args.job, args.quiet)
            doc = c.compare_report(args.job)
        if doc is None:
            opts = {k: v for k, v in job["options"].items() if k != "estimates_sha256"}
            new = c.submit_stored(job["log_sha256"], job["unit"], opts, "compare",
                                  args.ekf_estimates, instance=job["instance"])
            print(f"compare job {new['id']} queued on {new['instance']} for the log of job "
                  f"{args.job}")
            follow(c, new["id"], args.quiet)
            doc = c.compare_report(new["id"])
    print(format_table(doc))
    if args.out:
        _write_json(args.out, doc)
    if args.report:
        from memscal.compare.report import write_html

        write_html(doc, args.report)
        print(f"report: {args.report}")
    return 0


def run_cancel(args) -> int:
    with _client(args) as c:
        st = c.cancel(args.job)
    print(f"job {args.job}: {st['state']}")
    return 0
