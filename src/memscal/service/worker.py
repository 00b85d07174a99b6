"""The job process: ``python -m memscal.service.worker --serve`` runs calibration (the
smoother) or comparison (smoother + filter) jobs, one at a time, whose specs arrive as JSON
lines on stdin (``worker SPEC_JSON`` runs one and exits).

GTSAM holds the GIL while it solves, so jobs run here and not in the service process. The
worker talks to the service over its stdout, one JSON object per line:
``{"progress": {"phase", "fraction", "partial"}}`` while it runs (``partial``: the current
smoother estimate, SI, with 1-sigma), then ``{"done": {"coefficients": path, "compare":
path | null}}`` or ``{"error": message}`` per job, with ``"recycle": true`` if the worker
exits after it (memory held above RECYCLE_RSS_BYTES). Result files are written atomically
into the spec's ``out_dir``. ``--serve --priority idle|nice [--cpus 0,1] --parent PID``: the
worker first takes its CPU priority and CPUs (ServiceConfig.worker_priority, worker_cpus)
and dies with the service (PR_SET_PDEATHSIG, and a broken stdout pipe); set here rather than
in a preexec_fn of the service, which would make the service fork() its whole address space
with the GIL held (~20 ms with every query waiting) instead of vfork().

Spec (JSON): job_id, kind ("calibrate" | "compare"), unit, log_path, options (see
docs/api.md, submit), estimates_path (compare with a user's estimates) or null, out_dir.

Public names: run_job, smoother_config, take_priority, take_cpus, die_with, main.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from pathlib import Path

from memscal.errors import MemscalError
from memscal.resources import rss_bytes

#: A worker holding more memory than this after a job exits (a fresh one starts): small jobs
#: reuse a warm process (imports take ~0.8 s), a long log's memory is given back (the
#: smoother peaks at ~0.5 GB for an hour of driving, ~1.15 GB for four).
#: The service sets it per job (``recycle_rss_bytes``, configuration worker_recycle_mb).
RECYCLE_RSS_BYTES = 800 << 20

#: Job options that map onto SmootherConfig fields, with their types.
SMOOTHER_OPTIONS = {"keyframe_dt_s": float, "chunk_keyframes": int, "use_increments": bool,
                    "use_attitude": bool, "use_velocity": bool, "use_position": bool,
                    "use_standstill": bool, "final_solver": str,
                    "estimate_time_offset": bool, "regularize_stamps": bool,
                    "estimate_groups": str, "auto_hold": bool, "adapt_reference_errors": str,
                    "adapt_drift": bool, "vehicle": str}


def smoother_config(options: dict):
    """SmootherConfig of validated job options (memscal.graph.config.tuning_fields for the
    self-tuning ones)."""
    from memscal.graph.config import SmootherConfig, tuning_fields

    kw = {k: options[k] for k in SMOOTHER_OPTIONS if k in options}
    kw.update(tuning_fields(options))
    return SmootherConfig(**kw)


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


class _Reporter:
    """Throttled progress lines: at most one per ``interval_s`` unless a partial estimate
    arrives or the phase changes."""

    def __init__(self, interval_s: float):
        self.interval_s = interval_s
        self._last = (0.0, "")

    def __call__(self, phase: str, fraction: float, est=None) -> None:
        now = time.monotonic()
        if est is None and phase == self._last[1] and now - self._last[0] < self.interval_s:
            return
        self._last = (now, phase)
        partial = None
        if est is not None:
            from memscal.graph.factors import CAL_NAMES

            partial = {"time_s": float(est.time_s), "keyframes": int(est.keyframes),
                       "names": list(CAL_NAMES),
                       "calibration": [float(x) for x in est.calibration[:len(CAL_NAMES)]],
                       "sigma": [float(x) for x in est.sigma[:len(CAL_NAMES)]]}
        _emit({"progress": {"phase": phase, "fraction": float(fraction), "partial": partial}})


def run_job(spec: dict) -> dict:
    """Run a job spec; returns the paths of the result files."""
    from memscal.coefficients import CoefficientSet, save_coefficients
    from memscal.io.reader import read_log

    options = spec["options"]
    out = Path(spec["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    report = _Reporter(float(spec.get("progress_interval_s", 0.5)))
    factory = (CoefficientSet.from_json(options["factory"], "option 'factory'")
               if options.get("factory") else None)
    t0 = time.perf_counter()
    compare_path = None
    if spec["kind"] == "compare":
        report("reading log", 0.0)
        log = read_log(spec["log_path"])
        from memscal.compare import read_user_estimates, run_comparison, save_document

        truth = (CoefficientSet.from_json(options["truth"], "option 'truth'")
                 if options.get("truth") else None)
        user = read_user_estimates(spec["estimates_path"]) if spec.get("estimates_path") \
            else None
        cmp = run_comparison(log, truth=truth, factory=factory, user=user,
                             smoother_config=smoother_config(options),
                             progress=lambda ph, f: report(ph, f),
                             partial=lambda f, est: report("smoother", f, est),
                             log_path=str(spec["log_path"]),
                             inputs={"job": spec["job_id"], "log_sha256": spec["log_sha256"]})
        result = cmp.smoother_result
        compare_path = out / "compare.json"
        save_document(cmp.document, compare_path)
    else:
        from memscal.graph import calibrate_file

        result = calibrate_file(spec["log_path"], smoother_config(options), factory=factory,
                                progress=report)
    coeffs = result.coefficients
    coeffs.unit_serial = spec["unit"]
    coeffs.report = dict(result.report)
    coeffs.report.update(run_time_s=time.perf_counter() - t0, job=spec["job_id"],
                         log_sha256=spec["log_sha256"])
    coeff_path = out / "coefficients.json"
    save_coefficients(coeffs, coeff_path)
    return {"coefficients": str(coeff_path),
            "compare": str(compare_path) if compare_path else None}


def _run_reporting(spec: dict) -> dict:
    """Run one spec; the message that reports its end (done or error)."""
    try:
        return {"done": run_job(spec)}
    except MemscalError as exc:
        return {"error": str(exc)}
    except Exception as exc:
        traceback.print_exc()
        sys.stderr.flush()
        return {"error": f"internal error in the worker: {type(exc).__name__}: {exc}"}


#: Nice value of workers with priority "nice".
WORKER_NICE = 10
_PR_SET_PDEATHSIG = 1


def take_priority(priority: str) -> None:
    """This process's CPU priority: "idle" (SCHED_IDLE: any other task preempts it at once;
    "nice" where SCHED_IDLE is unavailable) or "nice" (WORKER_NICE above its own)."""
    if priority == "idle" and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return
        except OSError:
            pass
    os.nice(WORKER_NICE)


def take_cpus(cpus: str) -> None:
    """Run on these CPUs only ("0,1": Linux CPU numbers; ServiceConfig.worker_cpus)."""
    os.sched_setaffinity(0, {int(c) for c in cpus.split(",")})


def die_with(parent_pid: int) -> None:
    """SIGKILL for this process when the thread that started it ends (Linux); at once
    where that parent is already gone."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        return                       # not Linux: the worker still stops on a broken pipe
    if os.getppid() != parent_pid:
        os._exit(3)


def main(argv: list[str] | None = None) -> int:
    """``worker SPEC_JSON`` runs one job; ``worker --serve [--priority P] [--cpus C]
    [--parent PID]`` runs the specs that arrive on stdin, one JSON line each, until stdin
    closes or the process holds more than RECYCLE_RSS_BYTES after a job (the service then
    starts a fresh worker)."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] == "--serve":
            opts = dict(zip(argv[1::2], argv[2::2], strict=False))
            if "--parent" in opts:
                die_with(int(opts["--parent"]))
            if "--priority" in opts:
                take_priority(opts["--priority"])
            if "--cpus" in opts:
                take_cpus(opts["--cpus"])
            for line in sys.stdin:
                if line.strip():
                    spec = json.loads(line)
                    msg = _run_reporting(spec)
                    # "recycle": this worker exits now; the service gives it no next job
                    msg["recycle"] = rss_bytes() > spec.get("recycle_rss_bytes",
                                                            RECYCLE_RSS_BYTES)
                    _emit(msg)
                    if msg["recycle"]:
                        return 0
            return 0
        _emit(_run_reporting(json.loads(argv[0])))
        return 0
    except BrokenPipeError:          # the service is gone
        return 3


if __name__ == "__main__":
    raise SystemExit(main())
