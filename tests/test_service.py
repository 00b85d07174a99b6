"""The calibration service end to end: `memscal serve` runs in its own process, clients talk
to it over Zenoh on 127.0.0.1 (this process, or more processes), no mocks.

Short simulated drives (60 s stationary + 120 s driving, 4 MB) keep each job near 1 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from memscal.coefficients import CoefficientSet, load_coefficients
from memscal.service.api import ServiceError
from memscal.service.client import Client
from memscal.service.logstore import file_sha256
from service_helpers import (
    PYTHON,
    ROOT,
    ServiceProcess,
    cli,
    connected_client,
    free_port,
    pid_alive,
    plain_router,
    running_service,
    short_drive,
    wait_for,
    write_drive,
)

CHUNK = 256 * 1024           # service limit in these tests: oversize chunks are rejected
#: the workers on this host's last CPU (worker_cpus), checked where the workers are
SERVICE_CONFIG = {"max_chunk_bytes": CHUNK, "max_queue": 50, "progress_interval_s": 0.1,
                  "worker_cpus": sorted(os.sched_getaffinity(0))[-1:]}


@pytest.fixture(scope="module")
def drive():
    return short_drive()


@pytest.fixture(scope="module")
def log_path(tmp_path_factory, drive):
    return write_drive(tmp_path_factory.mktemp("logs") / "drive.mcap", drive)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    data = tmp_path_factory.mktemp("svc") / "data"
    with running_service(data, "svc-main", SERVICE_CONFIG) as svc:
        yield svc


@pytest.fixture(scope="module")
def client(service):
    with connected_client(service) as c:
        yield c


def _vector(doc: dict) -> np.ndarray:
    c = CoefficientSet.from_json(doc)
    return np.concatenate([c.gyro.bias, c.accel.bias, c.gyro.matrix.ravel(),
                           c.accel.matrix.ravel()])


def _sigmas(doc: dict) -> np.ndarray:
    c = CoefficientSet.from_json(doc)
    return np.concatenate([c.gyro.bias_sigma, c.accel.bias_sigma])


def test_submit_progress_fetch(client, service, drive, log_path):
    """Upload, submit, progress publications with partial estimates, fetch by job and by
    unit serial; the result equals the same calibration run locally."""
    from memscal.graph import SmootherConfig, calibrate

    job = client.submit(log_path, unit="SIM-0001", chunk_bytes=CHUNK)
    assert job["state"] == "queued" and job["instance"] == "svc-main"
    updates: list[dict] = []
    final = client.wait(job["id"], on_update=updates.append, timeout_s=120)
    assert final["state"] == "done", final
    phases = [u["phase"] for u in updates]
    assert "smoothing" in phases and phases[-1] == "done", phases
    partials = [u["partial"] for u in updates if u.get("partial")]
    assert partials, "no partial estimate was published"
    assert len(partials[0]["calibration"]) == len(partials[0]["sigma"]) == 24
    assert all(s > 0 for s in partials[0]["sigma"])
    fracs = [u["fraction"] for u in updates if u["state"] == "running"]
    assert fracs == sorted(fracs) and fracs[-1] > 0.5

    result = client.result(job["id"])
    latest = client.latest("SIM-0001")
    assert latest["job"] == job["id"] and latest["coefficients"] == result
    assert result["unit"]["serial"] == "SIM-0001"
    # the worker runs memscal.graph.calibrate on the stored log: same numbers as here
    local = calibrate(drive.log, SmootherConfig())
    assert np.allclose(_vector(result), local.calibration, rtol=1e-9, atol=1e-15)
    # and they are right: the 6 biases within 5 sigma of the simulated truth (the smoother's
    # sigmas are consistent, test_graph; P(|z| > 5) = 6e-7 per bias)
    truth = np.concatenate([drive.truth.gyro.bias, drive.truth.accel.bias])
    assert np.all(np.abs(_vector(result)[:6] - truth) < 5 * _sigmas(result))

    assert any(j["id"] == job["id"] and j["state"] == "done" for j in client.jobs())
    units = {u["unit"]: u for u in client.units()}
    assert units["SIM-0001"]["latest_job"] == job["id"]
    hist = client.history("SIM-0001")
    assert hist[0]["job"] == job["id"]

    # the same content again: nothing re-sent, a second job, history grows
    up = client.upload(log_path)
    assert up["resumed_from"] == log_path.stat().st_size


def test_cli_submit_wait_fetch(service, log_path, tmp_path):
    """The CLI verbs as separate processes: submit --wait, fetch --unit --out, jobs, status."""
    e = ["--connect", service.endpoint]
    out = tmp_path / "c.json"
    r = cli("submit", str(log_path), "--unit", "SIM-0001", "--wait", "--out", str(out),
            "--chunk-bytes", str(CHUNK), *e)
    assert r.returncode == 0, r.stderr
    assert "done" in r.stdout and "upload" in r.stderr and "smoothing" in r.stderr
    assert load_coefficients(out).unit_serial == "SIM-0001"
    fetched = tmp_path / "f.json"
    r = cli("fetch", "--unit", "SIM-0001", "--out", str(fetched), *e)
    assert r.returncode == 0, r.stderr
    assert fetched.read_text() == out.read_text()
    r = cli("status", "no-such-job", *e)
    assert r.returncode == 2 and "unknown job 'no-such-job'" in r.stderr
    assert "Traceback" not in r.stderr
    r = cli("jobs", *e)
    assert r.returncode == 0 and "SIM-0001" in r.stdout


def test_compare_remote_with_uploaded_estimates(client, service, drive, log_path, tmp_path):
    """compare-remote JOB --ekf-estimates: the user's on-board estimates (a coefficients
    file) are uploaded, a compare job runs on the job's stored log, and the report holds
    filter, smoother and user; a file that is not an estimates file is rejected."""
    from memscal.coefficients import save_coefficients

    job = next(j for j in client.jobs(unit="SIM-0001", state="done")
               if j["kind"] == "calibrate")
    est = tmp_path / "onboard.json"
    save_coefficients(drive.truth, est)           # the "user" estimate: the truth itself
    out = tmp_path / "cmp.json"
    r = cli("compare-remote", job["id"], "--ekf-estimates", str(est), "--out", str(out),
            "--quiet", "--connect", service.endpoint)
    assert r.returncode == 0, r.stderr
    assert "u−s/σ" in r.stdout and "free-inertial dS" in r.stdout
    doc = json.loads(out.read_text())
    assert set(doc["estimators"]) == {"filter", "smoother", "user"}
    user = [row["user"]["value"] for row in doc["coefficients"][:3]]
    assert np.allclose(user, drive.truth.gyro.bias)
    bad = tmp_path / "bad.csv"
    bad.write_text("this,is\nnot,estimates\n")
    err = _error(lambda: client.upload(bad, "estimates", instance=service.instance))
    assert err.code == "invalid_estimates" and str(err).startswith("invalid estimates file")


def _error(fn) -> ServiceError:
    with pytest.raises(ServiceError) as info:
        fn()
    return info.value


def test_malformed_requests_get_error_replies_while_a_job_runs(client, service, tmp_path):
    """Each kind of bad request gets an error reply naming the problem while a (longer)
    comparison job keeps running, and that job then completes."""
    from memscal.service import api
    from memscal.service.logstore import sha256_hex

    long_log = write_drive(tmp_path / "long.mcap", short_drive(600.0, 120.0), "SIM-LONG")
    job = client.submit(long_log, unit="SIM-LONG", kind="compare", chunk_bytes=CHUNK)
    wait_for(lambda: client.status(job["id"])["state"] == "running", 30, "the job to start")
    inst = service.instance
    data = b"x" * 1000
    sha = sha256_hex(data)
    client._request(api.key(inst, "upload", "begin"),
                    payload={"sha256": sha, "size": len(data), "name": "x.mcap"})

    errors = {
        "bad_selector": lambda: client._request(api.key(inst, "upload", sha, "chunk"),
                                                {"offset": "abc", "sha256": sha}, data),
        "bad_payload": lambda: client._request(api.key(inst, "submit"), payload=b"{not json"),
        "unknown_job": lambda: client.status("0123456789abcdef"),
        "checksum": lambda: client._request(api.key(inst, "upload", sha, "chunk"),
                                            {"offset": 0, "sha256": "0" * 64}, data),
        "too_large": lambda: client._request(
            api.key(inst, "upload", sha, "chunk"),
            {"offset": 0, "sha256": sha256_hex(b"y" * (CHUNK + 1))}, b"y" * (CHUNK + 1)),
        "unknown_request": lambda: client._request(api.key(inst, "frobnicate")),
        "unknown_log": lambda: client._request(api.key(inst, "submit"),
                                               payload={"log_sha256": "f" * 64, "unit": "U1"}),
    }
    messages = {}
    for code, fn in errors.items():
        err = _error(fn)
        assert err.code == code, (code, str(err))
        messages[code] = str(err)
    assert "offset='abc'" in messages["bad_selector"] or "offset=" in messages["bad_selector"]
    assert "not JSON" in messages["bad_payload"]
    assert "checksum mismatch" in messages["checksum"]
    assert f"exceeds the service limit of {CHUNK} bytes" in messages["too_large"]
    # bad options and names
    good_sha = file_sha256(long_log)
    err = _error(lambda: client.submit_stored(good_sha, "SIM-LONG", {"keyframe_dt_s": -1},
                                              instance=inst))
    assert err.code == "bad_payload" and "keyframe_dt_s" in str(err)
    err = _error(lambda: client.submit_stored(good_sha, "bad/serial", instance=inst))
    assert "unit serial" in str(err)
    err = _error(lambda: client.submit_stored(good_sha, "OTHER-UNIT", instance=inst))
    assert err.code == "unit_mismatch" and "SIM-LONG" in str(err)

    # an unreadable upload and a log with NaN samples: rejected with the validator's findings
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 100)
    err = _error(lambda: client.upload(junk, instance=inst))
    assert err.code == "invalid_log" and err.detail[0]["severity"] == "fatal"
    assert str(service.data_dir) not in str(err) + json.dumps(err.detail)   # no server paths
    sim = copy_with_nan(short_drive())
    bad = write_drive(tmp_path / "nan.mcap", sim)
    err = _error(lambda: client.upload(bad, instance=inst, chunk_bytes=CHUNK))
    assert err.code == "invalid_log"
    nan = [f for f in err.detail if f["severity"] == "error"]
    assert nan and nan[0]["channel"] == "/mems/imu" and nan[0]["time_s"] is not None
    assert "NaN" in str(err) or "nan" in str(err).lower()

    # still running, or already done on a fast machine: not stopped by the bad input
    assert client.status(job["id"])["state"] in ("running", "done"), \
        "the job stopped under bad input"
    final = client.wait(job["id"], timeout_s=180)
    assert final["state"] == "done" and final["attempts"] == 1, final
    doc = client.compare_report(job["id"])
    assert set(doc["estimators"]) >= {"filter", "smoother"}
    # a calibrate job has no compare report: the error says what to do
    calib = next(j for j in client.jobs(unit="SIM-0001", state="done")
                 if j["kind"] == "calibrate")
    assert _error(lambda: client.compare_report(calib["id"])).code == "no_compare"


def copy_with_nan(sim):
    import copy

    log = copy.copy(sim.log)
    mems = copy.copy(log.mems)
    mems.dtheta_rad = mems.dtheta_rad.copy()
    mems.dtheta_rad[5000:5010, 1] = np.nan
    log.mems = mems
    out = copy.copy(sim)
    out.log = log
    return out


def test_cancel_queued_and_running(client, service, log_path, tmp_path):
    long_log = write_drive(tmp_path / "long2.mcap", short_drive(600.0, 120.0), "SIM-CANCEL")
    running = client.submit(long_log, unit="SIM-CANCEL", kind="compare", chunk_bytes=CHUNK)
    queued = client.submit_stored(file_sha256(long_log), "SIM-CANCEL",
                                  instance=service.instance)
    wait_for(lambda: client.status(running["id"])["state"] == "running", 30, "job start")
    assert client.cancel(queued["id"])["state"] == "cancelled"
    assert client.cancel(running["id"])["state"] == "cancelled"
    assert _error(lambda: client.cancel(running["id"])).code == "not_active"
    assert _error(lambda: client.result(running["id"])).code == "not_done"
    assert client.status(queued["id"])["state"] == "cancelled"


def test_upload_resumes_after_client_killed(client, service, tmp_path):
    log = write_drive(tmp_path / "resume.mcap", short_drive(), "SIM-RESUME")
    size = log.stat().st_size
    chunk = 64 * 1024
    proc = subprocess.Popen([PYTHON, str(ROOT / "tests" / "service_helpers.py"), "upload-steps",
                             service.endpoint, str(log), str(chunk)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        acked = []
        for _ in range(3):
            acked.append(int(proc.stdout.readline()))
            proc.stdin.write("\n")
            proc.stdin.flush()
        acked.append(int(proc.stdout.readline()))     # 4 chunks acknowledged, 5th waits
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert acked == [chunk * k for k in range(1, 5)]
    sent = []
    up = client.upload(log, chunk_bytes=chunk, on_chunk=sent.append)
    # everything acknowledged before the kill was on disk: the upload continues there
    assert up["resumed_from"] == 4 * chunk
    assert sent[0] == 5 * chunk and sent[-1] == size
    assert up["sha256"] == file_sha256(log) and up["size"] == size
    job = client.submit_stored(up["sha256"], "SIM-RESUME", instance=up["instance"])
    assert client.wait(job["id"], timeout_s=120)["state"] == "done"


@pytest.mark.slow
def test_sigkill_mid_job_then_restart_completes(tmp_path):
    """SIGKILL the service while a job solves (a second one queued): its worker dies with
    it; after a restart on the same data both jobs complete, the earlier result is still
    served, and a client that was following the job through the crash sees it done."""
    svc = ServiceProcess(tmp_path / "data", instance="svc-kill", config=SERVICE_CONFIG)
    port = svc.port
    waiter = None
    try:
        svc.start()
        first = write_drive(tmp_path / "first.mcap", short_drive(), "SIM-KILL")
        long_log = write_drive(tmp_path / "long.mcap", short_drive(600.0, 120.0), "SIM-KILL")
        with Client([svc.endpoint], timeout_s=30) as c:
            done0 = c.submit(first, unit="SIM-KILL", chunk_bytes=CHUNK)
            assert c.wait(done0["id"], timeout_s=60)["state"] == "done"
            result0 = c.result(done0["id"])
            job1 = c.submit(long_log, unit="SIM-KILL", kind="compare", chunk_bytes=CHUNK)
            job2 = c.submit_stored(job1["log_sha256"], "SIM-KILL", instance=svc.instance)
            wait_for(lambda: (c.status(job1["id"])["fraction"] or 0) > 0.05, 60,
                     "job 1 to make progress")
        # a client following job 1 (a separate process) outlives the service's death
        waiter = subprocess.Popen([PYTHON, "-m", "memscal.cli.main", "status", job1["id"],
                                   "--wait", "--connect", svc.endpoint, "--timeout", "5"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert f"job {job1['id']}" in waiter.stderr.readline()    # it follows the job now
        workers = svc.worker_pids()
        svc.sigkill()
        wait_for(lambda: not pid_alive(workers[-1]), 10, "the worker to die with the service")

        svc2 = ServiceProcess(tmp_path / "data", port=port, instance="svc-kill",
                              config=SERVICE_CONFIG)
        svc2.log_path = tmp_path / "restart.log"
        svc = svc2.start()
        assert f"job {job1['id']} was interrupted: queued again" in svc.log()
        with Client([svc.endpoint], timeout_s=30) as c:
            final1 = c.wait(job1["id"], timeout_s=180)
            final2 = c.wait(job2["id"], timeout_s=180)
            assert final1["state"] == final2["state"] == "done"
            assert final1["attempts"] == 2 and final2["attempts"] == 1
            assert c.result(done0["id"]) == result0
            assert c.compare_report(job1["id"])["estimators"]
            hist = c.history("SIM-KILL")
            assert {h["job"] for h in hist} == {done0["id"], job1["id"], job2["id"]}
        out, err = waiter.communicate(timeout=60)
        assert waiter.returncode == 0, err
        assert json.loads(out)["state"] == "done"
    finally:
        if waiter is not None and waiter.poll() is None:
            waiter.kill()
        svc.stop()


@pytest.mark.slow   # a load test, ~40 s; keeps the default suite under 10 min
def test_twenty_clients_submit_at_once(tmp_path):
    """20 client processes submit 20 different logs (20 units) at the same moment to a
    service with 2 workers: every one gets its own unit's coefficients back."""
    svc = ServiceProcess(tmp_path / "data", instance="svc-twenty", workers=2,
                         config=SERVICE_CONFIG)
    try:
        svc.start()
        sim = short_drive(60.0, 60.0)
        logs = [write_drive(tmp_path / f"u{i:02d}.mcap", sim, f"UNIT-{i:02d}")
                for i in range(20)]
        procs = [subprocess.Popen(
            [PYTHON, "-m", "memscal.cli.main", "submit", str(p), "--unit", f"UNIT-{i:02d}",
             "--wait", "--quiet", "--out", str(tmp_path / f"c{i:02d}.json"), "--connect",
             svc.endpoint, "--chunk-bytes", str(CHUNK)], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True) for i, p in enumerate(logs)]
        try:
            outs = [p.communicate(timeout=240) for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
        for i, (p, (_out, err)) in enumerate(zip(procs, outs, strict=True)):
            assert p.returncode == 0, f"client {i}: {err}"
            assert load_coefficients(tmp_path / f"c{i:02d}.json").unit_serial == f"UNIT-{i:02d}"
        with Client([svc.endpoint]) as c:
            jobs = c.jobs(limit=100)
            assert len(jobs) == 20 and all(j["state"] == "done" for j in jobs)
            assert len({j["log_sha256"] for j in jobs}) == 20
            assert len(c.units()) == 20
        # never more than the 2 workers at once: the rest waited in the queue
        events = sorted([(j["started_s"], 1) for j in jobs] + [(j["finished_s"], -1)
                                                               for j in jobs])
        assert max(np.cumsum([e[1] for e in events])) == 2
    finally:
        svc.stop()


def test_two_instances_behind_one_router(tmp_path):
    """Two service instances, each a client of one router: a client that knows only the
    router finds both by liveliness, submits to the second one and queries jobs and units
    across both. (As peers of one another they would not meet: on the embedded default an
    instance takes no other session's instance declarations, config.serving_guard.)"""
    a = ServiceProcess(tmp_path / "a", instance="svc-a", config=SERVICE_CONFIG)
    b = ServiceProcess(tmp_path / "b", instance="svc-b", config=SERVICE_CONFIG)
    with plain_router() as router:
        _run_two_instances(a, b, router, tmp_path)


def _run_two_instances(a, b, router, tmp_path):
    try:
        a.connect = b.connect = router
        a.start()
        b.start()
        log = write_drive(tmp_path / "two.mcap", short_drive(60.0, 60.0), "SIM-TWO")
        with Client([router]) as c:
            wait_for(lambda: c.instances() == ["svc-a", "svc-b"], 15, "both instances")
            ja = c.submit_stored(c.upload(log, instance="svc-a", chunk_bytes=CHUNK)["sha256"],
                                 "SIM-TWO", instance="svc-a")
            up = c.upload(log, instance="svc-b", chunk_bytes=CHUNK)
            jb = c.submit_stored(up["sha256"], "SIM-TWO", instance="svc-b")
            assert jb["instance"] == "svc-b"
            assert c.wait(ja["id"], timeout_s=60)["state"] == "done"
            assert c.wait(jb["id"], timeout_s=60)["state"] == "done"
            assert {j["id"] for j in c.jobs()} == {ja["id"], jb["id"]}
            assert c.status(jb["id"])["instance"] == "svc-b"
            hist = c.history("SIM-TWO")
            assert sorted(c._store_of) == ["svc-a", "svc-b"]          # two stores, both asked
            assert len(set(c._store_of.values())) == 2
            assert {h["job"] for h in c.history("SIM-TWO")} == {ja["id"], jb["id"]}
            assert {h["instance"] for h in hist} == {"svc-a", "svc-b"}
            assert c.latest("SIM-TWO")["job"] == hist[0]["job"]
    finally:
        b.stop()
        a.stop()


def test_a_client_follows_instances_coming_and_going(tmp_path):
    """Once a client has looked the instances up, liveliness subscribers keep its view: an
    instance that starts later is read from, one that stops is dropped, with no further
    lookup (each read then costs one round trip)."""
    a = ServiceProcess(tmp_path / "a", instance="svc-a", config=SERVICE_CONFIG)
    b = ServiceProcess(tmp_path / "b", instance="svc-b", config=SERVICE_CONFIG)
    with plain_router() as router:
        a.connect = b.connect = router
        try:
            b.start()          # b's key into the trust list, which a client reads once
            b.stop()
            a.start()
            with Client([router]) as c:
                wait_for(lambda: c.instances() == ["svc-a"], 15, "instance a")
                assert c._live() == ["svc-a"] and c._seeded
                b.start()
                wait_for(lambda: c._live() == ["svc-a", "svc-b"], 15, "b by its token")
                assert sorted(c._store_of) == ["svc-a", "svc-b"]
                assert c.info("svc-b")["instance"] == "svc-b"
                b.stop()
                wait_for(lambda: c._live() == ["svc-a"], 15, "b's token gone")
                assert "svc-b" not in c._store_of
                assert c._seeded, "the view was never looked up again"
        finally:
            b.stop()
            a.stop()


def test_workers_run_under_the_configured_cpu_priority(tmp_path):
    """worker_priority "idle": SCHED_IDLE (queries preempt solves at once); "nice": nice
    10 above the service's own; worker_cpus: those CPUs only; the worker takes them itself
    (the service starts it without a preexec_fn, by vfork); anything else is refused at
    start."""
    from memscal.service.worker import WORKER_NICE

    for priority in ("idle", "nice"):
        proc = subprocess.Popen([sys.executable, "-m", "memscal.service.worker", "--serve",
                                 "--priority", priority, "--parent", str(os.getpid())],
                                stdin=subprocess.PIPE)
        try:
            want = ((os.SCHED_IDLE, None) if priority == "idle" else
                    (os.SCHED_OTHER, min(19, os.getpriority(os.PRIO_PROCESS, 0) + WORKER_NICE)))

            def taken(pid=proc.pid, want=want):
                nice = os.getpriority(os.PRIO_PROCESS, pid)
                return os.sched_getscheduler(pid) == want[0] and want[1] in (None, nice)

            wait_for(taken, 10, f"the {priority} worker's priority")
        finally:
            proc.stdin.close()
            assert proc.wait(timeout=30) == 0          # stdin closed: it ends cleanly
    # worker_cpus: the worker runs on those CPUs only
    cpu = min(os.sched_getaffinity(0))
    proc = subprocess.Popen([sys.executable, "-m", "memscal.service.worker", "--serve",
                             "--cpus", str(cpu), "--parent", str(os.getpid())],
                            stdin=subprocess.PIPE)
    try:
        wait_for(lambda: os.sched_getaffinity(proc.pid) == {cpu}, 10, "the worker's CPUs")
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=30) == 0
    # a worker whose service is already gone when it starts ends at once
    orphan = subprocess.run([sys.executable, "-m", "memscal.service.worker", "--serve",
                             "--parent", "1"], stdin=subprocess.PIPE, timeout=30)
    assert orphan.returncode == 3
    bad = tmp_path / "bad.json"
    bad.write_text('{"worker_priority": "fast"}')
    r = cli("serve", "--data", str(tmp_path / "d"), "--config", str(bad))
    assert r.returncode == 2 and "worker_priority must be one of idle, nice" in r.stderr
    for cpus in ("[]", "[1.5]", "[true]", "[4096]", '"0"'):
        bad.write_text(f'{{"worker_cpus": {cpus}}}')
        r = cli("serve", "--data", str(tmp_path / "d"), "--config", str(bad))
        assert r.returncode == 2 and "worker_cpus must be a non-empty list" in r.stderr, cpus


def test_the_service_counts_its_read_answer_times(client, service, drive, log_path):
    """The metrics histogram memscal_read_answer_seconds counts every read answered
    (cumulative buckets up to +Inf = _count); the service's workers run SCHED_IDLE on
    the CPUs of worker_cpus."""
    def counts():
        text = client.metrics(service.instance)
        return {line.split('le="')[1].split('"')[0]: int(line.rsplit(" ", 1)[1])
                for line in text.splitlines()
                if line.startswith("memscal_read_answer_seconds_bucket")}, text

    job = client.submit(log_path, drive.log.metadata.unit_serial, chunk_bytes=CHUNK)
    assert client.wait(job["id"], timeout_s=120)["state"] == "done"
    before, _ = counts()
    for _ in range(25):
        client.status(job["id"])
    after, text = counts()
    assert after["+Inf"] - before["+Inf"] >= 25
    values = list(after.values())
    assert values == sorted(values), "buckets are cumulative"
    assert f'memscal_read_answer_seconds_count{{instance="{service.instance}"}} ' \
        f'{after["+Inf"]}' in text
    pids = [p for p in service.worker_pids() if pid_alive(p)]
    assert pids and all(os.sched_getscheduler(p) == os.SCHED_IDLE for p in pids)
    assert all(os.sched_getaffinity(p) == set(SERVICE_CONFIG["worker_cpus"]) for p in pids)


def test_second_service_on_the_same_data_is_refused(service):
    r = cli("serve", "--data", str(service.data_dir), "--listen",
            f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "in use by another memscal serve" in r.stderr
    assert f"pid {service.proc.pid}" in r.stderr


def test_serve_rejects_bad_configuration(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"workers": 0, "colour": "blue"}')
    r = cli("serve", "--data", str(tmp_path / "d"), "--config", str(bad))
    assert r.returncode == 2 and "unknown configuration key(s) colour" in r.stderr
    r = subprocess.run([sys.executable, "-m", "memscal.cli.main", "status", "x", "--connect",
                        "tcp/127.0.0.1:1", "--timeout", "1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "cannot reach a Zenoh peer or router at tcp/127.0.0.1:1" in r.stderr


@pytest.mark.slow   # ~30 s; keeps the default suite under 10 min
def test_recycled_workers_take_no_next_job(tmp_path):
    """worker_recycle_mb 0: every worker exits after its job (as after a one-hour log);
    jobs queued meanwhile still run, each on a fresh worker, none is lost."""
    cfg = dict(SERVICE_CONFIG, worker_recycle_mb=0)
    svc = ServiceProcess(tmp_path / "data", instance="svc-recycle", config=cfg)
    try:
        svc.start()
        log = write_drive(tmp_path / "r.mcap", short_drive(60.0, 60.0), "SIM-RECYCLE")
        with Client([svc.endpoint]) as c:
            up = c.upload(log, chunk_bytes=CHUNK)
            jobs = [c.submit_stored(up["sha256"], "SIM-RECYCLE", instance=svc.instance)
                    for _ in range(3)]
            finals = [c.wait(j["id"], timeout_s=120) for j in jobs]
        assert [f["state"] for f in finals] == ["done"] * 3
        assert [f["attempts"] for f in finals] == [1, 1, 1]
        assert len(set(svc.worker_pids())) == 3
    finally:
        svc.stop()


def test_submit_options_map_onto_the_smoother_configuration():
    """`memscal submit` flags become job options that the worker turns into SmootherConfig
    fields (no service needed: the mapping alone)."""
    from memscal.cli.client_cmd import _options
    from memscal.cli.main import build_parser
    from memscal.errors import MemscalError
    from memscal.service.worker import smoother_config

    def opts(*flags):
        return _options(build_parser().parse_args(["submit", "log.mcap", "--unit", "SN1",
                                                    *flags]))

    assert opts() == {}
    assert smoother_config(opts()).use_attitude is None          # automatic
    cfg = smoother_config(opts("--attitude", "--standstill", "--no-velocity",
                               "--keyframe-dt", "0.5"))
    assert (cfg.use_attitude, cfg.use_standstill, cfg.use_velocity, cfg.keyframe_dt_s) == \
        (True, True, False, 0.5)
    assert smoother_config(opts("--no-attitude")).use_attitude is False
    with pytest.raises(MemscalError, match="exclude each other"):
        opts("--attitude", "--no-attitude")
