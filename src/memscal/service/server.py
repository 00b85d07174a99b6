"""The calibration service: one Zenoh session answering the key-expression API
(docs/api.md) under ``memscal/v1/<instance>/``, a job store (the data folder's SQLite, or
PostgreSQL shared by a cluster: memscal.service.stores), a content-addressed upload store
(the data folder, or shared blobs: memscal.service.sharedlogs) and worker processes
(memscal.service.worker), at most ``workers`` at once, the rest queued in submission order.

A cluster: instances sharing one store and one blob store answer for each other (any
instance's status, jobs, units and fetch come from the shared store) and take each
other's queued jobs. A job is claimed under a lease (``lease_s``) that its instance renews
while the worker runs; a lease not renewed (the instance was killed) expires and any
instance queues the job again; a result is stored only under the lease it was computed
under (published exactly once). An instance that finds its lease gone (taken over,
cancelled through another instance) stops the worker.

Durability: an upload chunk is acknowledged after fsync, a job after its row is committed,
a result is committed with the job's ``done`` state in one transaction (only while the
job is still running: a cancel that came first wins); a job found ``running`` at start
(the service was killed) is queued again, as is a job whose worker died without a report
(killed, out of memory), up to ``max_attempts`` runs. Bad requests get an error reply
(JSON ``{"error", "code", "detail"}``, no server paths) and the service keeps serving.

Faults of its own storage: a full disk or a database error while a job runs fails that
job with the reason and frees its slot; where even that cannot be written, the ending is
kept in memory and written as soon as the store takes writes again (the scheduler
retries it), so the queue never stalls. A second process serving the same instance id
(a copied data folder) is refused at start.

Public names: Service.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from memscal import __version__
from memscal.errors import MemscalError
from memscal.service import api, queries
from memscal.service.api import RequestError
from memscal.service.blobstore import BlobError, open_blobs
from memscal.service.config import ServiceConfig, serving_guard, zenoh_config
from memscal.service.identity import InstanceKey, RequestVerifier, TrustList
from memscal.service.jobstore import STATES, JobStore, QuotaError
from memscal.service.logstore import LogStore, storage_error
from memscal.service.metrics import MetricsServer, ServiceStats, render
from memscal.service.sharedlogs import SharedLogStore
from memscal.service.stores import STORE_ERRORS, instance_id, open_store

_BAD_SEVERITIES = ("fatal", "error")


#: Room above max_chunk_bytes in the transport's largest message: the request's key,
#: selector and framing.
RX_MARGIN_BYTES = 64 << 10


def _compact(document: str) -> str:
    """A JSON document without the file's indentation (a quarter of a coefficients file's
    bytes, which every fetch would send, hash and parse); kept as it is if it is not JSON."""
    try:
        return json.dumps(json.loads(document), separators=(",", ":"))
    except ValueError:
        return document


def _quality(coefficients: str) -> dict | None:
    """``{"verdict", "reasons", "determined"}`` of a coefficients document's report.quality
    (None where it has none): stored beside the result, so that a status need not parse the
    document (``determined.weak`` decides whether it may be a unit's latest)."""
    try:
        q = json.loads(coefficients)["report"]["quality"]
        return {"verdict": q.get("verdict"), "reasons": q.get("reasons"),
                "determined": q.get("determined")}
    except (ValueError, KeyError, TypeError, AttributeError):
        return None



def _lock_data_dir(data: Path):
    """Hold ``<data>/serve.lock`` (flock) while the service runs: one service per folder."""
    import fcntl

    fh = open(data / "serve.lock", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        owner = fh.read().strip() or "?"
        fh.close()
        raise MemscalError(f"{data}: the data folder is in use by another memscal serve "
                           f"(pid {owner}); give each instance its own --data") from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


class _Worker:
    """A long-lived worker process (``python -m memscal.service.worker --serve``): job specs
    on its stdin, one at a time; its stderr (tracebacks) goes to ``log_path``."""

    def __init__(self, log_path: Path, priority: str, cpus: list[int] | None = None):
        self.log_path = log_path
        where = ["--cpus", ",".join(map(str, cpus))] if cpus else []
        # no preexec_fn: the worker takes its priority and death signal itself, so that
        # this starts it by vfork (a fork of the service holds the GIL ~20 ms)
        with open(log_path, "ab") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "memscal.service.worker", "--serve", "--priority",
                 priority, *where, "--parent", str(os.getpid())],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
        self.run: _Running | None = None
        self.retiring = False            # announced it exits after its job: no next job
        self.monitor: threading.Thread | None = None

    def send(self, spec: dict) -> None:
        self.proc.stdin.write((json.dumps(spec) + "\n").encode())
        self.proc.stdin.flush()


class _Running:
    """A job on a worker and what the worker reported."""

    def __init__(self, job: dict, worker: _Worker):
        self.job = job
        self.worker = worker
        self.done: dict | None = None
        self.error: str | None = None
        self.reported = False            # the worker said anything about this job
        self.cancelled = False


class _AnswerCache:
    """Encoded read answers by selector, all valid for one job-store version (a commit by
    anyone empties it). An answer computed from a version is stored under it only if that
    is still the current one, so nothing older than the store is ever served."""

    MAX_ENTRIES = 4096

    def __init__(self):
        self._version: int | None = None
        self._entries: dict[str, tuple[bytes, bytes]] = {}
        self._lock = threading.Lock()

    def get(self, version: int, selector: str) -> tuple[bytes, bytes] | None:
        with self._lock:
            if version != self._version:
                self._version, self._entries = version, {}
                return None
            return self._entries.get(selector)

    def put(self, version: int, selector: str, answer: tuple[bytes, bytes]) -> None:
        with self._lock:
            if version == self._version and len(self._entries) < self.MAX_ENTRIES:
                self._entries[selector] = answer


class Service:
    """``Service(config).start()``; ``serve_forever()`` until SIGTERM/SIGINT or ``stop()``."""

    def __init__(self, config: ServiceConfig, instance: str | None = None,
                 log=None):
        self.cfg = config.check()
        self.data = Path(config.data_dir)
        self.data.mkdir(parents=True, exist_ok=True)
        self._data_roots = sorted({str(self.data.resolve()), str(self.data)}, key=len,
                                  reverse=True)        # the longer first: it may hold the other
        self._lock_file = _lock_data_dir(self.data)
        self.jobs = open_store(config.store, self.data)
        self.shared = not isinstance(self.jobs, JobStore)
        if self.shared and not config.blobs:
            raise MemscalError("service configuration: a shared store (store "
                               "postgresql://...) needs shared blobs as well (blobs "
                               "s3://bucket/prefix or a shared folder): another instance "
                               "could not read the logs kept in this one's data folder")
        self.blobs = open_blobs(config.blobs, self.data) if config.blobs else None
        self.files = (LogStore(self.data, config.max_chunk_bytes, config.max_upload_bytes)
                      if self.blobs is None else
                      SharedLogStore(self.jobs, self.blobs, self.data / "scratch",
                                     config.max_chunk_bytes, config.max_upload_bytes))
        self.instance = api.check_name(instance_id(self.jobs, self.data, instance),
                                       "instance id")
        self.store_id = self.jobs.store_id()
        self.stats = ServiceStats()
        self._metrics = None
        self.key = InstanceKey.load_or_create(config.identity_key or self.data / "identity.pem")
        self.verifier = None
        if config.roles is not None:
            self.verifier = (RequestVerifier(config.client_ca) if config.client_ca
                             else RequestVerifier.from_zenoh_config(config.zenoh_config))
            if self.verifier is None:
                raise MemscalError("service configuration: roles need client certificates: "
                                   "a zenoh_config with TLS (root_ca_certificate) or client_ca")
        self._log = log or (lambda msg: print(f"memscal serve: {msg}", file=sys.stderr,
                                              flush=True))
        self._cond = threading.Condition()
        self._running: dict[str, _Running] = {}
        self._workers: list[_Worker] = []
        self._stop = threading.Event()
        # job endings the store could not take (a full disk): written when it can again
        self._unwritten: dict[str, tuple[str, str]] = {}
        self._pool = ThreadPoolExecutor(max_workers=8, thread_name_prefix="query")
        self._answers = _AnswerCache()
        self.session = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Service:
        import zenoh

        listen, connect = self.cfg.endpoints()
        self._refuse_a_twin(listen, connect)
        again, failed = self.jobs.requeue_interrupted(self.cfg.max_attempts,
                                                      instance=self.instance)
        for job_id in again:
            self._log(f"job {job_id} was interrupted: queued again")
        for job_id in failed:
            self._log(f"job {job_id} was interrupted {self.cfg.max_attempts} times: failed")
        zcfg = zenoh_config(listen, connect, self.cfg.zenoh_config)
        # a message larger than a chunk is dropped by the transport before it is taken in
        zcfg.insert_json5("transport/link/rx/max_message_size",
                          str(self.cfg.max_chunk_bytes + RX_MARGIN_BYTES))
        if not self.cfg.zenoh_config:
            zcfg.insert_json5("access_control", json.dumps(serving_guard()))
        try:
            self.session = zenoh.open(zcfg)
        except Exception as exc:
            why = str(exc).split("  at /", 1)[0]
            raise MemscalError(f"cannot open the Zenoh session (listen {listen or 'as in '}"
                               f"{'' if listen else self.cfg.zenoh_config}, connect "
                               f"{connect or '-'}): {why}") from None
        self._expire_uploads()
        # what is alive now (modules, configuration, the session) lives as long as the
        # service: frozen, the cyclic collector never walks it again. A full collection of
        # it takes ~20 ms with the GIL held, a stall of every query in flight
        gc.collect()
        gc.freeze()
        self._queryable = self.session.declare_queryable(api.key(self.instance, "**"),
                                                         self._on_query)
        self._token = self.session.liveliness().declare_token(
            api.instance_token(self.instance))
        self._store_token = self.session.liveliness().declare_token(
            api.store_token(self.store_id, self.instance))
        self._scheduler = threading.Thread(target=self._schedule, name="scheduler",
                                           daemon=True)
        self._scheduler.start()
        self._leases = threading.Thread(target=self._keep_leases, name="leases", daemon=True)
        self._leases.start()
        if self.cfg.metrics_listen:
            self._metrics = MetricsServer(self.cfg.metrics_listen, self.metrics_text,
                                          self.ready).start()
        where = ", ".join(listen) if listen else f"the endpoints of {self.cfg.zenoh_config}"
        if self.cfg.trust_self:
            self._trust_self()
        self._log(f"instance {self.instance} identity {self.key.public_b64} (clients elsewhere: "
                  f"memscal trust add {self.instance} {self.key.public_b64})")
        self._log(f"instance {self.instance} listening on {where}"
                  + (f", connected to {', '.join(connect)}" if connect else "")
                  + f"; data in {self.data}; store {self._store_label()}; "
                  f"{self.cfg.workers} worker(s)")
        return self

    #: Seconds a start waits for another process's token of the same instance id.
    TWIN_WAIT_S = 1.0

    def _refuse_a_twin(self, listen, connect) -> None:
        """Refuse to start where another process already serves this instance id (a copied
        data folder would run every job twice and split the units' results). Asked over a
        client session of the same endpoints: the service's own session does not take
        other sessions' instance tokens on the embedded default (config.serving_guard)."""
        if not (connect or self.cfg.zenoh_config):
            return                       # connected to nobody yet: a twin finds us instead
        import zenoh

        try:
            probe = zenoh.open(zenoh_config([], connect, self.cfg.zenoh_config,
                                            mode="client"))
        except Exception:                # unreachable: the service's own open says so
            return
        try:
            replies = list(probe.liveliness().get(api.instance_token(self.instance),
                                                  timeout=self.TWIN_WAIT_S))
        finally:
            probe.close()
        if any(r.ok is not None for r in replies):
            raise MemscalError(f"instance id {self.instance!r} is already served by another "
                               "memscal serve on this network (a copied data folder?): give "
                               "this one its own id with --instance")

    def _trust_self(self) -> None:
        """Add this instance to the trust list of the user running it (a service account
        without a writable home gets a line saying so; its clients add it themselves)."""
        try:
            trust = TrustList()
            if trust.add(self.instance, self.key.public_b64):
                self._log(f"added {self.instance} to the trust list {trust.path}")
        except (OSError, MemscalError) as exc:
            self._log(f"could not add {self.instance} to the local trust list ({exc}); "
                      "clients add it with memscal trust add")

    def _expire_uploads(self) -> None:
        for sha in self.files.expire(self.cfg.upload_expiry_s):
            self._log(f"upload {sha[:12]} abandoned for {self.cfg.upload_expiry_s:.0f} s: "
                      "deleted")
        self._expired_at = time.monotonic()

    def serve_forever(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self._stop.set())
        self._stop.wait()
        self.close()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        """Stop: workers are terminated and their jobs queued again for the next start."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
            workers = list(self._workers)
        self._scheduler.join(timeout=10)
        self._leases.join(timeout=10)
        if self._metrics is not None:
            self._metrics.stop()
        for w in workers:
            w.proc.terminate()
        for w in workers:
            w.proc.wait()
            if w.monitor is not None:
                w.monitor.join(timeout=10)
        for obj in (self._token, self._store_token, self._queryable):
            obj.undeclare()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self.session.close()
        self.jobs.close()
        self._lock_file.close()
        self._log("stopped")

    # ------------------------------------------------------------------ scheduling
    def _schedule(self) -> None:
        """Claim queued jobs (under a lease) while a worker slot is free and start them
        (workers are spawned here, up to ``workers``: a worker's death signal is tied to the
        thread that started it, this one). The log is fetched from shared blobs before the
        lock is taken."""
        while not self._stop.is_set():
            self._write_endings()
            if time.monotonic() - self._expired_at > 3600.0:
                self._expire_uploads()
            with self._cond:
                free = len(self._running) < self.cfg.workers
            job = None
            if free:
                try:
                    job = self.jobs.claim_next(self.instance, self.cfg.lease_s)
                except STORE_ERRORS as exc:
                    self._log(f"job store unreadable ({exc}); retrying")
            if job is None:
                with self._cond:
                    self._cond.wait(timeout=1.0)
                continue
            try:
                spec = self._spec(job)
            except (BlobError, OSError) as exc:      # its log unreachable: later, or failed
                why = f"its log could not be read ({exc})"
                self._log(f"job {job['id']}: {why}")
                self._retry(job["id"], why)
                continue
            with self._cond:
                worker = next((w for w in self._workers if w.run is None
                               and not w.retiring and w.proc.poll() is None), None)
                if worker is None and len(self._workers) < self.cfg.workers:
                    worker = self._spawn()
                if worker is None:          # a retiring worker still holds the slot
                    self._requeue(job["id"])
                    self._cond.wait(timeout=1.0)
                    continue
                self._assign(worker, job, spec)

    def _retry(self, job_id: str, why: str) -> None:
        try:
            if not self.jobs.retry_or_fail(job_id, self.cfg.max_attempts, why,
                                           instance=self.instance):
                self.stats.failed()
        except STORE_ERRORS as exc:         # its lease expires and another instance tries
            self._log(f"job {job_id} not queued again ({exc})")

    def _requeue(self, job_id: str) -> None:
        try:
            self.jobs.requeue(job_id, instance=self.instance)
        except STORE_ERRORS as exc:
            self._log(f"job {job_id} not queued again ({exc}); its lease will expire")

    def _keep_leases(self) -> None:
        """Renew the leases of this instance's running jobs every lease_s / 3 and queue
        again the jobs of any instance whose lease expired. A lease that cannot be renewed
        (the job was cancelled or taken over elsewhere) stops its worker: its run ends
        without a word to the store."""
        period = self.cfg.lease_s / 3.0
        while not self._stop.wait(period):
            with self._cond:
                runs = list(self._running.values())
            for run in runs:
                try:
                    held = self.jobs.renew_lease(run.job["id"], self.instance,
                                                 self.cfg.lease_s)
                except STORE_ERRORS as exc:
                    self._log(f"job {run.job['id']}: lease not renewed ({exc})")
                    continue
                if not held:
                    with self._cond:
                        # a run whose worker has reported its end is ending: its result
                        # (or failure) is being written, which is why the lease is gone
                        stop = (run.worker.run is run and not run.cancelled
                                and run.done is None and run.error is None)
                        if stop:
                            run.cancelled = True
                            run.worker.proc.kill()
                    if stop:
                        self._log(f"job {run.job['id']}: its lease is gone (cancelled or "
                                  "taken over by another instance): worker stopped")
            try:
                again, failed = self.jobs.requeue_expired(self.cfg.max_attempts)
            except STORE_ERRORS as exc:
                self._log(f"expired leases not checked ({exc})")
                continue
            for job_id in again:
                self._log(f"job {job_id}: its lease expired; queued again")
            for job_id in failed:
                self._log(f"job {job_id}: its lease expired {self.cfg.max_attempts} times; "
                          "failed")
            if again:
                with self._cond:
                    self._cond.notify_all()

    def _spawn(self) -> _Worker:
        logs = self.data / "logs"
        logs.mkdir(exist_ok=True)
        w = _Worker(logs / "workers.log", self.cfg.worker_priority, self.cfg.worker_cpus)
        w.monitor = threading.Thread(target=self._monitor, args=(w,), daemon=True,
                                     name=f"worker-{w.proc.pid}")
        w.monitor.start()
        self._workers.append(w)
        return w

    def _spec(self, job: dict) -> dict:
        """The worker's job spec; the log (and estimates) as local files (fetched from
        shared blobs into the scratch folder's cache where they are kept there)."""
        job_id = job["id"]
        out = self.data / "jobs" / job_id
        out.mkdir(parents=True, exist_ok=True)
        est_sha = job["options"].get("estimates_sha256")
        log_path = self.files.stored(job["log_sha256"])
        est_path = self.files.stored(est_sha) if est_sha else None
        if log_path is None or (est_sha and est_path is None):
            raise OSError(f"log {job['log_sha256'][:12]} is not in the store")
        return {"job_id": job_id, "kind": job["kind"], "unit": job["unit"],
                "log_path": str(log_path), "log_sha256": job["log_sha256"],
                "options": {k: v for k, v in job["options"].items()
                            if k != "estimates_sha256"},
                "estimates_path": str(est_path) if est_path else None,
                "out_dir": str(out), "progress_interval_s": self.cfg.progress_interval_s,
                "recycle_rss_bytes": self.cfg.worker_recycle_mb << 20}

    def _assign(self, worker: _Worker, job: dict, spec: dict) -> None:
        """Called with the lock held; the job is claimed (running, leased by this
        instance)."""
        job_id = job["id"]
        run = _Running(job, worker)
        worker.run = run
        self._running[job_id] = run
        try:
            worker.send(spec)
        except OSError:          # the worker died just now: its monitor concludes the run
            pass
        self._log(f"job {job_id} ({job['kind']}, unit {job['unit']}) started, worker pid "
                  f"{worker.proc.pid}")

    def _publish(self, job_id: str, doc: dict) -> None:
        import zenoh

        key = api.job_key(self.instance, job_id, "progress")
        payload = api.encode(doc)
        try:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                             attachment=self.key.attachment(
                                 self.instance, "", key, hashlib.sha256(payload).digest()))
        except Exception as exc:  # a closed session at shutdown
            self._log(f"job {job_id}: progress not published ({exc})")

    def _monitor(self, worker: _Worker) -> None:
        """Read a worker's reports until it exits (recycled, killed by cancel, crashed)."""
        for line in worker.proc.stdout:
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                continue
            run = worker.run
            if run is None:
                continue
            job_id = run.job["id"]
            run.reported = True
            if "progress" in msg:
                p = msg["progress"]
                try:
                    self.jobs.set_progress(job_id, p["phase"], p["fraction"],
                                           p.get("partial"), instance=self.instance)
                except STORE_ERRORS as exc:   # a full disk: the job goes on, unrecorded
                    self._log(f"job {job_id}: progress not stored ({exc})")
                self._publish(job_id, {"job": job_id, "state": "running", **p})
            elif "done" in msg or "error" in msg:
                worker.retiring = bool(msg.get("recycle"))
                run.done, run.error = msg.get("done"), msg.get("error")
                self._end_run(run, None)
        rc = worker.proc.wait()
        worker.proc.stdout.close()
        worker.proc.stdin.close()
        with self._cond:
            if worker in self._workers:
                self._workers.remove(worker)
            run = worker.run
            self._cond.notify_all()
        if run is not None:
            self._end_run(run, rc)

    def _end_run(self, run: _Running, rc: int | None) -> None:
        """Record how a run ended (``rc``: the worker's exit status if it died) and free
        its worker."""
        job_id = run.job["id"]
        try:
            state, error = self._conclude(run, rc)
        except STORE_ERRORS as exc:      # the result could not be stored
            state, error = self._fail(job_id, f"the service could not record the job's end "
                                              f"({exc})")
        except Exception as exc:         # a bug: the job fails, the monitor and slot go on
            self._log(f"job {job_id}: internal error ending it:\n{traceback.format_exc()}")
            state, error = self._fail(job_id, f"internal error ending the job: "
                                              f"{type(exc).__name__}: {exc}")
        finally:
            with self._cond:
                self._running.pop(job_id, None)
                if run.worker.run is run:
                    run.worker.run = None
                self._cond.notify_all()
        if state is not None:
            self._publish(job_id, {"job": job_id, "state": state, "phase": state,
                                   "fraction": 1.0 if state == "done" else None,
                                   "error": error, "partial": None})
            self._log(f"job {job_id} {state}" + (f": {error}" if error else ""))

    def _conclude(self, run: _Running, rc: int | None) -> tuple[str | None, str | None]:
        job_id = run.job["id"]
        if run.cancelled:
            return None, None
        if self._stop.is_set() and run.done is None:
            self.jobs.requeue(job_id, instance=self.instance)
            self._log(f"job {job_id} stopped with the service: queued for the next start")
            return None, None
        if not run.reported and rc == 0:         # a worker that exited before taking it
            self.jobs.requeue(job_id, instance=self.instance)
            self._log(f"job {job_id}: its worker exited before starting it; queued again")
            return None, None
        if run.done is not None:
            try:
                coeffs = Path(run.done["coefficients"]).read_text(encoding="utf-8")
                cmp = (Path(run.done["compare"]).read_text(encoding="utf-8")
                       if run.done.get("compare") else None)
            except OSError as exc:
                return self._fail(job_id, f"result files unreadable ({exc.strerror})")
            if not self.jobs.finish_job(job_id, run.job["unit"], _compact(coeffs),
                                        cmp and _compact(cmp), _quality(coeffs),
                                        instance=self.instance):
                return None, None        # cancelled (or taken over) while its result came in
            self.stats.finished(time.time() - (run.job.get("started_s") or time.time()))
            self._keep_outputs(job_id, Path(run.done["coefficients"]).parent)
            return "done", None
        if run.error is None:
            # died without a report (killed, out of memory): another worker tries again
            why = f"its worker died (exit status {rc}; see logs/workers.log)"
            if self.jobs.retry_or_fail(job_id, self.cfg.max_attempts, why,
                                       instance=self.instance):
                self._log(f"job {job_id}: {why}; queued again")
                return None, None
            self.stats.failed()
            return "failed", f"{why} ({self.cfg.max_attempts} attempts)"
        return self._fail(job_id, run.error)

    def _keep_outputs(self, job_id: str, out_dir: Path) -> None:
        """With shared blobs, the job's output files (coefficients, report, plots) are kept
        under ``jobs/<id>/`` there too (the store holds the documents that fetch answers;
        this copy is for people): best effort."""
        if self.blobs is None:
            return
        try:
            for f in sorted(out_dir.iterdir()):
                if f.is_file():
                    self.blobs.put_file(f"jobs/{job_id}/{f.name}", f)
        except (BlobError, OSError) as exc:
            self._log(f"job {job_id}: outputs not copied to the blob store ({exc})")

    def _fail(self, job_id: str, error: str) -> tuple[str, str]:
        error = self._scrub(error)
        self.stats.failed()
        try:
            self.jobs.end_job(job_id, "failed", error, instance=self.instance)
        except STORE_ERRORS as exc:      # a full disk: recorded once it takes writes again
            self._log(f"job {job_id}: its failure is not stored yet ({exc})")
            with self._cond:
                self._unwritten[job_id] = ("failed", error)
        return "failed", error

    def _scrub(self, text: str) -> str:
        """A message without the service's own paths (the data folder is ``<data>``)."""
        for root in self._data_roots:
            text = text.replace(root, "<data>")
        return text

    def _write_endings(self) -> None:
        """Write the job endings the store refused before (see the module docstring)."""
        with self._cond:
            pending = dict(self._unwritten)
        for job_id, (state, error) in pending.items():
            try:
                self.jobs.end_job(job_id, state, error, instance=self.instance)
            except STORE_ERRORS:
                return                    # still refused: next round
            with self._cond:
                self._unwritten.pop(job_id, None)
            self._log(f"job {job_id} {state} (recorded late): {error}")

    # ------------------------------------------------------------------ queries
    def _on_query(self, query) -> None:
        # reads from the store take well under a millisecond: answered on Zenoh's own
        # thread (a hand-over to the pool cost more than the answer); uploads, submits and
        # cancels, which may take seconds (a finish validates the whole log), go to the pool
        what = str(query.key_expr).rsplit("/", 1)[-1]
        if what in queries.INLINE_REQUESTS:
            t0 = time.perf_counter()
            self._answer(query)
            if what in queries.CACHED_READS:
                self.stats.answered(time.perf_counter() - t0)
        else:
            self._pool.submit(self._answer, query)

    def _answer(self, query) -> None:
        key = str(query.key_expr)
        try:
            parts = api.parse_key(key, self.instance)
            params = dict(query.parameters) if query.parameters else {}
            payload = query.payload.to_bytes() if query.payload is not None else b""
            att = queries.query_attachment(query)
            who = self._requester(att, key, payload)
            queries.authorize(who, parts)
            reply_key = api.key(self.instance, *parts)
            data, digest = self._answer_body(parts, params, payload, who, reply_key)
            query.reply(reply_key, data, attachment=self.key.attachment(
                self.instance, queries.nonce_of(att), reply_key, digest))
        except RequestError as exc:
            self._reply_err(query, str(exc), exc.code, exc.detail)
        except MemscalError as exc:
            self._reply_err(query, str(exc), "bad_request", None)
        except OSError as exc:
            self._log(f"storage error answering {key}: {exc}")
            err = storage_error(exc, "answer")
            self._reply_err(query, str(err), err.code, None)
        except BlobError as exc:
            self._log(f"blob store error answering {key}: {exc}")
            self._reply_err(query, f"the service could not answer: its blob store failed "
                            f"({exc.reason}); nothing was changed, try again later",
                            "storage_full" if exc.full else "storage", None)
        except STORE_ERRORS as exc:
            self._log(f"job store error answering {key}: {exc}")
            full = "full" in str(exc)
            self._reply_err(query, "the service could not answer: its job store "
                            + ("disk is full" if full else f"failed ({exc})")
                            + "; nothing was changed, try again later",
                            "storage_full" if full else "storage", None)
        except Exception as exc:
            self._log(f"internal error answering {key}:\n{traceback.format_exc()}")
            self._reply_err(query, f"internal error: {type(exc).__name__}: {exc}", "internal",
                            None)

    def _answer_body(self, parts: list[str], params: dict, payload: bytes,
                     who: queries.Requester, reply_key: str) -> tuple[bytes, bytes]:
        """The encoded answer and its SHA-256 digest. A read's answer depends only on the
        job store, so it is kept until the store next changes (the hot status and latest
        documents of polling clients are then neither queried, spliced nor hashed again)."""
        cacheable = parts[-1] in queries.CACHED_READS
        if cacheable:
            version = self.jobs.version()
            selector = reply_key + "?" + "&".join(f"{k}={v}" for k, v in sorted(params.items()))
            hit = self._answers.get(version, selector)
            if hit is not None:
                return hit
        body = self._dispatch(parts, params, payload, who)
        data = (body.encode() if isinstance(body, str) else body
                if isinstance(body, bytes) else api.encode(body))
        answer = data, hashlib.sha256(data).digest()
        if cacheable:
            self._answers.put(version, selector, answer)
        return answer

    def _requester(self, att: dict, key: str, payload: bytes) -> queries.Requester:
        """Without roles every session may do everything (one user's host); with roles, the
        verified certificate's common name and its role (None: none)."""
        if self.verifier is None:
            return queries.Requester("", "operator")
        name = self.verifier.common_name(att, queries.nonce_of(att), key, payload, time.time())
        return queries.Requester(name or "", self.cfg.roles.get(name) if name else None)

    def _reply_err(self, query, message: str, code: str, detail) -> None:
        if detail is not None:           # findings may quote the stored file's path
            detail = json.loads(self._scrub(json.dumps(detail)))
        try:
            query.reply_err(api.encode({"error": self._scrub(message), "code": code,
                                        "detail": detail, "instance": self.instance}))
        except Exception as exc:
            self._log(f"error reply not sent ({exc})")

    def _dispatch(self, parts: list[str], params: dict, payload: bytes, who: queries.Requester):
        match parts:
            case ["info"]:
                return self._info()
            case ["upload", "begin"]:
                req = api.decode(payload, "upload/begin")
                return {"sha256": req.get("sha256"), **self.files.begin(
                    req.get("sha256"), req.get("size"), req.get("kind", "log"),
                    req.get("name", ""), who.name, self.cfg.owner_quotas()[1])}
            case ["upload", sha, "chunk"]:
                offset = queries.int_param(params, "offset")
                chunk_sha = params.get("sha256")
                if not chunk_sha:
                    raise RequestError("selector parameter 'sha256' (of the chunk) is "
                                       "missing", "bad_selector")
                new = self.files.append(sha, offset, payload, chunk_sha)
                self.stats.uploaded(len(payload))
                return {"offset": new}
            case ["upload", sha, "finish"]:
                return self._finish_upload(sha)
            case ["submit"]:
                return self._submit(api.decode(payload, "submit"), who)
            case ["job", job_id, what]:
                return self._job_request(job_id, what, who)
            case ["jobs"]:
                state = params.get("state")
                if state is not None and state not in STATES:
                    raise RequestError(f"selector parameter state={state!r}: one of "
                                       f"{', '.join(STATES)}", "bad_selector")
                unit = params.get("unit")
                jobs = self.jobs.list_jobs(state, unit and api.check_name(unit, "unit"),
                                           queries.int_param(params, "limit", 100, low=1,
                                                             high=queries.MAX_LIST_LIMIT))
                return {"instance": self.instance, "store_id": self.store_id,
                        "jobs": [{k: v for k, v in j.items() if k not in ("partial", "options")}
                                 for j in jobs]}
            case ["units"]:
                return {"instance": self.instance, "store_id": self.store_id,
                        "units": self.jobs.units()}
            case ["metrics"]:
                return self.metrics_text()
            case ["unit", serial, "latest" | "history" as what]:
                return self._unit_request(api.check_name(serial, "unit"), what, params)
        raise RequestError(f"unknown request {'/'.join(parts)!r}: see docs/api.md",
                           "unknown_request")

    def _store_label(self) -> str:
        return ("PostgreSQL " + self.jobs.where) if self.shared else "SQLite (data folder)"

    def metrics_text(self) -> str:
        """Prometheus text (memscal.service.metrics.render) of the store and this instance."""
        with self._cond:
            running = len(self._running)
        return render(self.instance, {s: self.jobs.count(s) for s in STATES}, running,
                      self.stats)

    def ready(self) -> bool:
        """Whether this instance can serve: its Zenoh session is open and its store
        answers."""
        try:
            self.jobs.count("queued")
        except STORE_ERRORS:
            return False
        return self.session is not None and not self._stop.is_set()

    def _info(self) -> dict:
        with self._cond:
            running = len(self._running)
        return {"instance": self.instance, "version": __version__, "workers": self.cfg.workers,
                "running": running, "queued": self.jobs.count("queued"),
                "store": "postgresql" if self.shared else "sqlite", "store_id": self.store_id,
                "limits": {"max_chunk_bytes": self.cfg.max_chunk_bytes,
                           "max_upload_bytes": self.cfg.max_upload_bytes,
                           "max_queue": self.cfg.max_queue}}

    def _check_upload(self, path: Path, kind: str) -> dict:
        if kind == "estimates":
            from memscal.compare import read_user_estimates

            try:
                est = read_user_estimates(path)
            except MemscalError as exc:
                raise RequestError(f"invalid estimates file: {exc}", "invalid_estimates"
                                   ) from None
            return {"estimates": est.label}
        from memscal.io.validate import analyze_file

        report = analyze_file(path)
        findings = [asdict(f) for f in report.findings]
        bad = [f for f in report.findings if f.severity in _BAD_SEVERITIES]
        if bad:
            shown = "; ".join(f"{f.severity}: {f.message}" for f in bad[:5])
            more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
            raise RequestError(f"invalid calibration log ({len(bad)} fatal/error findings): "
                               f"{shown}{more}", "invalid_log", findings)
        meta = report.metadata
        return {"findings": findings, "unit_serial": meta.unit_serial,
                "imu_model": meta.imu_model}

    def _finish_upload(self, sha: str) -> dict:
        path, details = self.files.finish(sha, self._check_upload)
        row = self.jobs.file(sha)
        if row is None:
            kind = "estimates" if "estimates" in details else "log"
            kept = f"files/{path.name}" if self.blobs is not None else str(path)
            self.jobs.add_file(sha, kind, path.name, path.stat().st_size, kept, details)
            row = self.jobs.file(sha)
            self._log(f"stored {kind} {sha[:12]} ({row['size']} bytes)")
        return {"sha256": sha, "kind": row["kind"], "size": row["size"],
                "findings": row["details"].get("findings", []),
                "unit_serial": row["details"].get("unit_serial")}

    def _submit(self, req: dict, who: queries.Requester) -> dict:
        sha = req.get("log_sha256")
        row = self.jobs.file(sha) if isinstance(sha, str) else None
        if row is None or row["kind"] != "log":
            raise RequestError(f"submit: log {sha!r} is not stored here: upload it first "
                               "(upload/begin, chunk, finish)", "unknown_log")
        unit = api.check_name(req.get("unit"), "unit serial")
        logged = row["details"].get("unit_serial") or ""
        mismatch_ok = req.get("allow_unit_mismatch", False)
        if not isinstance(mismatch_ok, bool):
            raise RequestError(f"submit: allow_unit_mismatch must be true or false, got "
                               f"{mismatch_ok!r}", "bad_payload")
        if logged and logged != unit:
            if not mismatch_ok:
                raise RequestError(f"submit: the log is of unit {logged!r}, not {unit!r} (set "
                                   "allow_unit_mismatch to submit it anyway)", "unit_mismatch")
            if who.role != "operator":
                raise RequestError(f"submit: the log is of unit {logged!r}: only an operator "
                                   f"may store its result under {unit!r}", "forbidden")
        options = queries.check_options(req.get("options") or {})
        kind = req.get("kind", "calibrate")
        if not isinstance(kind, str):
            raise RequestError(f"submit: kind must be a string, got {kind!r}", "bad_payload")
        est = req.get("estimates_sha256")
        if est is not None:
            erow = self.jobs.file(est) if isinstance(est, str) else None
            if erow is None or erow["kind"] != "estimates":
                raise RequestError(f"submit: estimates {est!r} are not stored here: upload "
                                   "them first with kind 'estimates'", "unknown_estimates")
            options = {**options, "estimates_sha256": est}
            kind = "compare"
        if kind not in ("calibrate", "compare"):
            raise RequestError(f"submit: kind {kind!r} is not 'calibrate' or 'compare'",
                               "bad_payload")
        try:
            job = self.jobs.create_job(kind, unit, sha, options, self.cfg.max_queue, who.name,
                                       self.cfg.owner_quotas()[0])
        except QuotaError as exc:
            raise RequestError(f"submit: {exc}; try again when some have ended",
                               "quota") from None
        if job is None:
            raise RequestError(f"queue full: {self.cfg.max_queue} jobs queued or running; "
                               "try again later", "queue_full")
        with self._cond:
            self._cond.notify_all()
        self._log(f"job {job['id']} queued ({kind}, unit {unit}, log {sha[:12]})")
        return self._status(job)

    def _status(self, job: dict) -> dict:
        """The job row, and for a finished job its result's verdict (report.quality)."""
        out = dict(job, instance=self.instance)
        if job["state"] == "done":
            kept = self.jobs.result_quality(job["id"])      # not the 30-kB documents
            if kept:
                q = json.loads(kept)
            else:                        # a result stored before the column: once
                res = self.jobs.result(job["id"])
                q = _quality(res["coefficients"]) if res else None
                if q:
                    self.jobs.set_quality(job["id"], q)
            if q:
                out["quality"] = q
        return out

    def _job_request(self, job_id: str, what: str, who: queries.Requester):
        job = self.jobs.job(job_id)
        if job is None:
            raise RequestError(f"unknown job {job_id!r}", "unknown_job")
        if what == "status":
            return self._status(job)
        if what == "cancel":
            if who.role != "operator" and job["owner"] != who.name:
                raise RequestError(f"job {job_id} was submitted by {job['owner']!r}: only it "
                                   f"or an operator may cancel it, not {who.name!r}",
                                   "forbidden")
            return self._cancel(job)
        if what not in ("result", "compare"):
            raise RequestError(f"unknown request job/{job_id}/{what}: status, result, "
                               "compare or cancel", "unknown_request")
        if job["state"] != "done":
            why = job["error"] or f"{job['phase']} {100 * (job['fraction'] or 0):.0f}%"
            raise RequestError(f"job {job_id} is {job['state']} ({why}): no result",
                               "not_done", {"state": job["state"]})
        res = self.jobs.result(job_id)
        if what == "result":
            return res["coefficients"]
        if res["compare"] is None:
            raise RequestError(f"job {job_id} is a {job['kind']} job without a compare "
                               "report: submit a compare job (memscal compare-remote)",
                               "no_compare", {"log_sha256": job["log_sha256"]})
        return res["compare"]

    def _cancel(self, job: dict) -> dict:
        job_id = job["id"]
        with self._cond:
            run = self._running.get(job_id)
            ended = self.jobs.end_job(job_id, "cancelled", "cancelled by a client")
            if ended and run is not None and run.worker.run is run:
                run.cancelled = True
                run.worker.proc.kill()       # its monitor frees the slot; a new worker follows
        if not ended:
            job = self.jobs.job(job_id)
            raise RequestError(f"job {job_id} is already {job['state']}: nothing to cancel",
                               "not_active", {"state": job["state"]})
        self._log(f"job {job_id} cancelled")
        self._publish(job_id, {"job": job_id, "state": "cancelled", "phase": "cancelled",
                               "fraction": None, "error": None, "partial": None})
        return self._status(self.jobs.job(job_id))

    def _unit_request(self, serial: str, what: str, params: dict) -> bytes:
        limit = (1 if what == "latest" else
                 queries.int_param(params, "limit", 100, low=1, high=queries.MAX_LIST_LIMIT))
        rows = self.jobs.unit_results(serial, limit, latest_only=what == "latest")
        if not rows:
            failed = what == "latest" and bool(self.jobs.unit_results(serial, 1))
            raise RequestError(f"no coefficients for unit {serial!r} on instance "
                               f"{self.instance}" + (": its results are failed fits (verdict "
                                                     "fail); an operator may promote one "
                                                     "(memscal promote)" if failed else ""),
                               "unknown_unit")
        # the stored documents are spliced in as they are: no parse and re-encode of
        # 30 kB per entry (that was 80 % of a fetch's time)
        entries = [api.encode({"job": r["job_id"], "finished_s": r["finished_s"],
                               "kind": r["kind"], "log_sha256": r["log_sha256"],
                               "instance": self.instance, "store_id": self.store_id,
                               "verdict": r["verdict"],
                               "promoted": bool(r["promoted"])})[:-1]
                   + b',"coefficients":' + r["coefficients"].encode() + b"}" for r in rows]
        if what == "latest":
            return entries[0]
        return (b'{"unit":' + api.encode(serial) + b',"instance":' + api.encode(self.instance)
                + b',"store_id":' + api.encode(self.store_id) + b',"results":['
                + b",".join(entries) + b"]}")

