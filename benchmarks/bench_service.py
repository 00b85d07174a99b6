"""The calibration service under load: upload throughput, status/fetch latency with many
concurrent clients, and responsiveness while jobs are solving.

    python benchmarks/bench_service.py [--log LOG.mcap] [--minutes 59] [--clients 50]
                                       [--requests 40] [--workers 2] [--worker-cpus 1]

A ``memscal serve`` process (peer on 127.0.0.1, fresh data folder) and clients in other
processes, over Zenoh TCP loopback:

1. upload: a simulated drive of about 100 MB (``--minutes`` of driving after 740 s
   stationary; or ``--log``) in 1 MiB and 8 MiB chunks: transfer MB/s (chunks acknowledged
   after fsync), then finish (whole-file SHA-256 + log validation) separately;
2. latency, idle: one client alone (200 queries), then ``--clients`` Zenoh sessions (in 5
   processes, one thread per session) each send ``--requests`` queries alternating job
   status and fetch-latest-by-unit, all at once (closed loop: with N clients the median
   is about N / throughput); median, p99 and max round trip, requests per second overall;
3. the same while ``--workers`` calibration jobs of that log are solving (GTSAM holds the
   GIL in the workers, not in the service): the latencies must not collapse. A queue of
   ``--queue-per-worker`` jobs per worker keeps every worker solving until the paced run
   ends ("jobs solving throughout" checks it);
4. paced, while the jobs still solve: each of the ``--clients`` sessions sends one query
   every 1/``--rate`` s (an onboard computer polling), so the latency is the service's
   answer time under that load, not the queue of a closed loop; the sessions spread over
   ``--processes`` processes. Beside the round trip, the service's own histogram
   (memscal_read_answer_seconds) gives the bound under which 99 % of the reads spent
   their time in the service, and the workers' CPU use shows that they solved meanwhile.

Prints one JSON line per measurement and a summary. Peak RSS of the service process is
read from /proc (VmHWM). Every process runs on this machine: on 2 cores the clients, the
service and the solves share them, which the round trip includes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

#: Client processes the sessions are spread over (``--processes``).
PROCESSES = 5


def _load(endpoint: str, sessions: int, requests: int, job: str, unit: str,
          period_s: float = 0.0) -> None:
    """Child mode: ``sessions`` client sessions in threads, each sending ``requests``
    queries back to back (period_s 0) or one every period_s (from a random phase); prints
    latencies (s) as JSON."""
    import random

    from memscal.service.client import Client

    clients = [Client([endpoint], timeout_s=30) for _ in range(sessions)]
    lat: list[float] = []
    lock = threading.Lock()
    go = threading.Event()

    def run(c) -> None:
        go.wait()
        mine = []
        due = time.perf_counter() + random.uniform(0.0, period_s)
        for k in range(requests):
            if period_s:
                time.sleep(max(0.0, due - time.perf_counter()))
                due += period_s
            t0 = time.perf_counter()
            if k % 2:
                c.latest(unit)
            else:
                c.status(job)
            mine.append(time.perf_counter() - t0)
        with lock:
            lat.extend(mine)

    threads = [threading.Thread(target=run, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.perf_counter()
    go.set()
    for t in threads:
        t.join()
    print(json.dumps({"latencies_s": lat, "wall_s": time.perf_counter() - t0}), flush=True)
    for c in clients:
        c.close()


def _latency(endpoint: str, clients: int, requests: int, job: str, unit: str,
             period_s: float = 0.0, processes: int = PROCESSES) -> dict:
    per = [clients // processes + (i < clients % processes) for i in range(processes)]
    procs = [subprocess.Popen([sys.executable, __file__, "--child", endpoint, str(n),
                               str(requests), job, unit, str(period_s)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) for n in per if n]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        t0 = time.perf_counter()
        for p in procs:
            p.stdin.write("\n")
            p.stdin.flush()
        docs = [json.loads(p.stdout.readline()) for p in procs]
        wall = time.perf_counter() - t0
    finally:
        for p in procs:
            p.wait(timeout=60)
    lat = np.concatenate([d["latencies_s"] for d in docs]) * 1e3
    return {"clients": clients, "requests": int(lat.size), "median_ms": float(np.median(lat)),
            "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
            "requests_per_s": float(lat.size / wall)}


def _upload(client, path: Path, chunk: int, instance: str) -> dict:
    """Transfer and finish timed separately (begin/chunks, then finish)."""
    from memscal.service import api
    from memscal.service.logstore import file_sha256, sha256_hex

    size = path.stat().st_size
    sha = file_sha256(path)
    t0 = time.perf_counter()
    begin = client._request(api.key(instance, "upload", "begin"),
                            payload={"sha256": sha, "size": size, "name": path.name})
    assert begin["offset"] == 0, "a fresh data folder holds no upload"
    offset = 0
    with open(path, "rb") as fh:
        while offset < size:
            data = fh.read(chunk)
            offset = client._request(api.key(instance, "upload", sha, "chunk"),
                                     {"offset": offset, "sha256": sha256_hex(data)},
                                     data)["offset"]
    t1 = time.perf_counter()
    done = client._request(api.key(instance, "upload", sha, "finish"), timeout_s=300)
    t2 = time.perf_counter()
    return {"chunk_bytes": chunk, "size_mb": size / 1e6, "transfer_s": t1 - t0,
            "transfer_mb_s": size / 1e6 / (t1 - t0), "finish_s": t2 - t1,
            "total_mb_s": size / 1e6 / (t2 - t0), "sha256": done["sha256"]}


def _children_cpu_s(pid: int) -> float:
    """CPU time (user + system, s) so far of pid's child processes (the workers, started
    from any of the service's threads): the live ones' own, plus what pid has collected of
    those that ended (recycled workers)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")

    def fields(path: Path) -> list[str]:
        return path.read_text().rsplit(")", 1)[1].split()

    mine = fields(Path(f"/proc/{pid}/stat"))
    total = (int(mine[13]) + int(mine[14])) / tick          # cutime + cstime
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            f = fields(stat)
        except OSError:                   # ended meanwhile
            continue
        if int(f[1]) == pid:
            total += (int(f[11]) + int(f[12])) / tick       # utime + stime
    return total


def _answer_buckets(client, instance: str) -> dict[str, int]:
    """The service's read-answer histogram (memscal_read_answer_seconds): bound -> count."""
    out = {}
    for line in client.metrics(instance).splitlines():
        if line.startswith("memscal_read_answer_seconds_bucket"):
            out[line.split('le="', 1)[1].split('"', 1)[0]] = int(line.rsplit(" ", 1)[1])
    return out


def _service_p99_bound_ms(before: dict[str, int], after: dict[str, int]) -> float:
    """The smallest histogram bound (ms) under which 99 % of the reads answered between two
    scrapes took their time in the service."""
    total = after["+Inf"] - before["+Inf"]
    for bound in after:
        if after[bound] - before.get(bound, 0) >= 0.99 * total:
            return float("inf") if bound == "+Inf" else float(bound) * 1e3
    return float("inf")


def _rss_peak_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        _load(argv[1], int(argv[2]), int(argv[3]), argv[4], argv[5], float(argv[6]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, help="log to upload (default: simulate ~100 MB)")
    ap.add_argument("--minutes", type=float, default=59.0,
                    help="simulated driving, min (59: a 100 MB log)")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--requests", type=int, default=40, help="queries per client")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--processes", type=int, default=PROCESSES,
                    help="client processes the paced run's sessions are spread over "
                         f"(default {PROCESSES}; --clients: one session per process, as "
                         "separate onboard computers)")
    ap.add_argument("--worker-priority", choices=("idle", "nice"), default="idle",
                    help="the service's worker_priority (docs/api.md)")
    ap.add_argument("--worker-cpus", type=lambda v: [int(c) for c in v.split(",")],
                    help="the service's worker_cpus, e.g. 1 (docs/api.md; default every CPU)")
    ap.add_argument("--queue-per-worker", type=int, default=6,
                    help="jobs queued per worker for the loaded runs (enough that the "
                         "workers are still solving when they end)")
    ap.add_argument("--rate", type=float, default=4.0,
                    help="queries per second per client in the paced run (default 4)")
    args = ap.parse_args(argv)

    from memscal.progress import Progress
    from memscal.service.client import Client
    from memscal.service.launch import ServiceProcess

    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    log = args.log
    if log is None:
        from memscal.io.writer import write_log
        from memscal.sim.drive import SimConfig, simulate

        sim = simulate(SimConfig(profile="gkv10-bench", seed=1, driving_s=60 * args.minutes),
                       progress=Progress("simulate"))
        log = tmp / "drive.mcap"
        write_log(log, sim.log)
        unit = sim.log.metadata.unit_serial
    else:
        from memscal.io.reader import LogReader

        unit = LogReader(log).metadata.unit_serial
    results = {}
    for chunk in (1 << 20, 8 << 20):
        svc = ServiceProcess(tmp / f"data-{chunk}", instance="bench", workers=args.workers,
                             config={"worker_priority": args.worker_priority,
                                     "worker_cpus": args.worker_cpus})
        with svc, Client([svc.endpoint], timeout_s=120) as c:
            r = _upload(c, log, chunk, svc.instance)
            print(json.dumps({"upload": r}), flush=True)
            results[f"upload_{chunk >> 20}MiB"] = r
            if chunk != 1 << 20:
                continue
            job = c.submit_stored(r["sha256"], unit, instance=svc.instance)
            c.wait(job["id"], progress=Progress("calibrate"))
            one = _latency(svc.endpoint, 1, 200, job["id"], unit)
            print(json.dumps({"latency_one_client": one}), flush=True)
            results["latency_one_client"] = one
            idle = _latency(svc.endpoint, args.clients, args.requests, job["id"], unit)
            print(json.dumps({"latency_idle": idle}), flush=True)
            results["latency_idle"] = idle
            # a queue of jobs, so that every worker still solves at the end of the paced
            # run however fast this machine calibrates the log
            solving = [c.submit_stored(r["sha256"], unit, instance=svc.instance)
                       for _ in range(args.workers * args.queue_per_worker)]
            ok = False
            for _ in range(600):   # every worker in its solve (past reading the log)
                st = [c.status(j["id"]) for j in solving[:args.workers]]
                if all(s["state"] == "running" and s["phase"] == "smoothing" for s in st):
                    ok = True
                    break
                time.sleep(0.1)
            busy = _latency(svc.endpoint, args.clients, args.requests, job["id"], unit)
            cpu0, t0 = _children_cpu_s(svc.proc.pid), time.perf_counter()
            hist0 = _answer_buckets(c, svc.instance)
            paced = _latency(svc.endpoint, args.clients, args.requests, job["id"], unit,
                             1.0 / args.rate, args.processes)
            # the part of the round trip spent inside the service
            paced["service_p99_bound_ms"] = _service_p99_bound_ms(
                hist0, _answer_buckets(c, svc.instance))
            # the cores the workers used meanwhile: that they solved, not waited
            paced["worker_cpu_cores"] = ((_children_cpu_s(svc.proc.pid) - cpu0)
                                         / (time.perf_counter() - t0))
            st = [c.status(j["id"])["state"] for j in solving]
            busy["jobs_solving_throughout"] = paced["jobs_solving_throughout"] = \
                ok and st.count("running") == args.workers
            busy["jobs_done_meanwhile"] = st.count("done")
            paced["per_client_rate_hz"] = args.rate
            print(json.dumps({"latency_solving": busy}), flush=True)
            print(json.dumps({"latency_solving_paced": paced}), flush=True)
            results["latency_solving"] = busy
            results["latency_solving_paced"] = paced
            for j in reversed(solving):        # the queue is not needed past here
                if c.status(j["id"])["state"] in ("queued", "running"):
                    c.cancel(j["id"])
            results["service_rss_peak_mb"] = _rss_peak_mb(svc.proc.pid)
    u1, u8 = results["upload_1MiB"], results["upload_8MiB"]
    idle, busy = results["latency_idle"], results["latency_solving"]
    print(f"\nupload {u1['size_mb']:.0f} MB: {u1['transfer_mb_s']:.0f} MB/s in 1 MiB chunks "
          f"({u1['transfer_s']:.2f} s), {u8['transfer_mb_s']:.0f} MB/s in 8 MiB chunks; "
          f"finish (hash + validation) {u1['finish_s']:.2f} s")
    one = results["latency_one_client"]
    print(f"1 client, status/fetch latency: median {one['median_ms']:.1f} ms, p99 "
          f"{one['p99_ms']:.1f} ms")
    print(f"{idle['clients']} clients, status/fetch latency idle: median "
          f"{idle['median_ms']:.1f} ms, p99 {idle['p99_ms']:.1f} ms, "
          f"{idle['requests_per_s']:.0f} req/s")
    print(f"same while {args.workers} jobs solve: median {busy['median_ms']:.1f} ms, p99 "
          f"{busy['p99_ms']:.1f} ms, {busy['requests_per_s']:.0f} req/s (jobs solving "
          f"throughout: {busy['jobs_solving_throughout']})")
    paced = results["latency_solving_paced"]
    print(f"paced, {paced['clients']} clients at {args.rate:g} Hz each while the jobs solve: "
          f"median {paced['median_ms']:.1f} ms, p99 {paced['p99_ms']:.1f} ms, "
          f"{paced['requests_per_s']:.0f} req/s (jobs solving throughout: "
          f"{paced['jobs_solving_throughout']}, workers using "
          f"{paced['worker_cpu_cores']:.2f} cores; 99 % answered inside the service within "
          f"{paced['service_p99_bound_ms']:g} ms)")
    print(f"service peak RSS {results['service_rss_peak_mb']:.0f} MB")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
