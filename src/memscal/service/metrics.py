"""Operations figures of a service instance: counters kept in memory (ServiceStats), the
Prometheus text exposition of them and of the store's queue (``render``), and an HTTP
endpoint for scrapers and orchestrators (MetricsServer: ``GET /metrics``, ``/ready``,
``/live``). The same text answers the Zenoh key ``memscal/v1/<instance>/metrics``.

Public names: ServiceStats, MetricsServer, render.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from memscal.errors import MemscalError

#: Upper bounds (s) of the answer-time histogram's buckets: a read answered from the cache
#: takes well under a millisecond, a status/fetch target is 20 ms at the 99th percentile.
ANSWER_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)


class ServiceStats:
    """What this instance did since it started: finished jobs and their run times (s),
    failed jobs, upload bytes acknowledged, and the time from a read request's arrival in
    the service to its reply being handed to Zenoh (s, histogram over ANSWER_BUCKETS_S)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.jobs_finished = 0
        self.job_seconds = 0.0
        self.failures = 0
        self.upload_bytes = 0
        self.answer_counts = [0] * (len(ANSWER_BUCKETS_S) + 1)    # the last: above all
        self.answer_seconds = 0.0

    def answered(self, seconds: float) -> None:
        i = bisect.bisect_left(ANSWER_BUCKETS_S, seconds)
        with self._lock:
            self.answer_counts[i] += 1
            self.answer_seconds += seconds

    def finished(self, seconds: float) -> None:
        with self._lock:
            self.jobs_finished += 1
            self.job_seconds += max(0.0, float(seconds))

    def failed(self) -> None:
        with self._lock:
            self.failures += 1

    def uploaded(self, n_bytes: int) -> None:
        with self._lock:
            self.upload_bytes += int(n_bytes)


def _labels(**kw: str) -> str:
    return "{" + ",".join(f'{k}="{v}"' for k, v in kw.items()) + "}"


def render(instance: str, states: dict[str, int], running_here: int,
           stats: ServiceStats) -> str:
    """Prometheus text format 0.0.4. ``states``: jobs per state in the store (the whole
    cluster's where the store is shared); ``running_here``: this instance's."""
    inst = _labels(instance=instance)
    lines = ["# HELP memscal_jobs Jobs in the store per state (all instances sharing it).",
             "# TYPE memscal_jobs gauge"]
    lines += [f"memscal_jobs{_labels(instance=instance, state=k)} {v}"
              for k, v in states.items()]
    with stats._lock:
        finished, seconds = stats.jobs_finished, stats.job_seconds
        failures, upload = stats.failures, stats.upload_bytes
        counts, answer_s = list(stats.answer_counts), stats.answer_seconds
    lines += [
        "# HELP memscal_queue_depth Jobs queued or running in the store.",
        "# TYPE memscal_queue_depth gauge",
        f"memscal_queue_depth{inst} {states.get('queued', 0) + states.get('running', 0)}",
        "# HELP memscal_instance_running_jobs Jobs this instance's workers are solving.",
        "# TYPE memscal_instance_running_jobs gauge",
        f"memscal_instance_running_jobs{inst} {running_here}",
        "# HELP memscal_job_duration_seconds Run time of the jobs this instance finished.",
        "# TYPE memscal_job_duration_seconds summary",
        f"memscal_job_duration_seconds_count{inst} {finished}",
        f"memscal_job_duration_seconds_sum{inst} {seconds:.3f}",
        "# HELP memscal_upload_bytes_total Upload bytes this instance acknowledged.",
        "# TYPE memscal_upload_bytes_total counter",
        f"memscal_upload_bytes_total{inst} {upload}",
        "# HELP memscal_job_failures_total Jobs this instance ended as failed.",
        "# TYPE memscal_job_failures_total counter",
        f"memscal_job_failures_total{inst} {failures}",
        "# HELP memscal_read_answer_seconds Time from a read request's arrival (status, "
        "result, latest, history, jobs, units, compare) to its reply.",
        "# TYPE memscal_read_answer_seconds histogram"]
    cumulative = 0
    for bound, n in zip((*ANSWER_BUCKETS_S, "+Inf"), counts, strict=True):
        cumulative += n
        lines.append(f"memscal_read_answer_seconds_bucket"
                     f"{_labels(instance=instance, le=str(bound))} {cumulative}")
    lines += [f"memscal_read_answer_seconds_count{inst} {cumulative}",
              f"memscal_read_answer_seconds_sum{inst} {answer_s:.6f}"]
    return "\n".join(lines) + "\n"


class MetricsServer:
    """``host:port`` HTTP: ``/metrics`` (``text()``), ``/ready`` (200 while ``ready()`` is
    true, else 503: the store does not answer), ``/live`` (200). A thread of its own."""

    def __init__(self, listen: str, text: Callable[[], str], ready: Callable[[], bool]):
        host, _, port = listen.rpartition(":")
        try:
            address = (host.strip("[]") or "0.0.0.0", int(port))
        except ValueError:
            raise MemscalError(f"service configuration: metrics_listen {listen!r} is not "
                               "host:port") from None

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                path = self.path.split("?", 1)[0]
                if path == "/metrics":
                    try:
                        code, body = 200, text().encode()
                    except Exception as exc:          # the store is down: say so, 503
                        code, body = 503, f"# metrics unavailable: {exc}\n".encode()
                    ctype = "text/plain; version=0.0.4; charset=utf-8"
                elif path in ("/ready", "/live"):
                    ok = path == "/live" or ready()
                    code, body = (200, b"ok\n") if ok else (503, b"not ready\n")
                    ctype = "text/plain; charset=utf-8"
                else:
                    code, body, ctype = 404, b"/metrics, /ready or /live\n", "text/plain"
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):     # no line per scrape on stderr
                pass

        try:
            self.httpd = ThreadingHTTPServer(address, Handler)
        except OSError as exc:
            raise MemscalError(f"service configuration: metrics_listen {listen!r}: cannot "
                               f"listen ({exc.strerror})") from None
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="metrics",
                                        daemon=True)

    def start(self) -> MetricsServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
