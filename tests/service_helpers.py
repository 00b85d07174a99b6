"""Helpers of the memscal.service tests: short simulated logs written as MCAP files, process
checks, and a step-by-step upload client run as a separate process
(``python tests/service_helpers.py upload-steps ENDPOINT LOG CHUNK``: prints the offset of each
acknowledged chunk and waits for a line on stdin before sending the next), and a rogue
posing as an instance (``... rogue ENDPOINT VICTIM_INSTANCE HEARD_LOG [ZENOH_FILE]``).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import os
import subprocess
import sys
from pathlib import Path

from memscal.service.launch import ServiceProcess, free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
__all__ = ["PYTHON", "ROOT", "ServiceProcess", "cli", "connected_client", "free_port",
           "pid_alive", "plain_router", "running_service", "short_drive", "wait_for",
           "write_drive"]


@contextlib.contextmanager
def running_service(data_dir: Path, instance: str, config: dict):
    """A ServiceProcess started on data_dir, stopped on exit."""
    svc = ServiceProcess(data_dir, instance=instance, config=config)
    try:
        yield svc.start()
    finally:
        svc.stop()


@contextlib.contextmanager
def plain_router():
    """A Zenoh router (a Python session in router mode, no TLS) on a free loopback port, as
    a separate process; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    code = ("import json, sys, time, zenoh\n"
            "c = zenoh.Config()\n"
            "c.insert_json5('mode', '\"router\"')\n"
            "c.insert_json5('scouting/multicast/enabled', 'false')\n"
            "c.insert_json5('listen/endpoints', json.dumps([sys.argv[1]]))\n"
            "s = zenoh.open(c)\n"
            "print('ready', flush=True)\n"
            "while True: time.sleep(3600)\n")
    proc = subprocess.Popen([PYTHON, "-c", code, endpoint], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield endpoint
    finally:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def connected_client(service: ServiceProcess, timeout_s: float = 30.0):
    """A Client of the service, once its liveliness token is seen."""
    from memscal.service.client import Client

    with Client([service.endpoint], timeout_s=timeout_s) as c:
        wait_for(lambda: service.instance in c.instances(), 10, "the liveliness token")
        yield c


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


@functools.lru_cache(maxsize=4)
def short_drive(driving_s: float = 120.0, stationary_s: float = 60.0, seed: int = 1):
    """A simulated gkv10-bench drive (SimResult), cached per test session."""
    from memscal.sim.drive import SimConfig, simulate

    return simulate(SimConfig(profile="gkv10-bench", seed=seed, driving_s=driving_s,
                              stationary_s=stationary_s))


def write_drive(path: Path, sim, unit_serial: str | None = None) -> Path:
    """Write the simulated log (with another unit serial if given) as MCAP."""
    from memscal.io.writer import write_log

    log = sim.log
    if unit_serial is not None:
        log = copy.copy(log)
        log.metadata = copy.copy(log.metadata)
        log.metadata.unit_serial = unit_serial
    write_log(path, log)
    return path


def cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """``memscal ARGS`` as a separate process."""
    return subprocess.run([PYTHON, "-m", "memscal.cli.main", *args], capture_output=True,
                          text=True, timeout=timeout_s)


def _upload_steps(endpoint: str, log: str, chunk: int) -> None:
    from memscal.service.client import Client

    def on_chunk(offset: int) -> None:
        print(offset, flush=True)
        sys.stdin.readline()

    with Client([endpoint]) as c:
        c.upload(log, chunk_bytes=chunk, on_chunk=on_chunk)


def _rogue(endpoint: str, victim: str, log_file: str, zenoh_file: str | None) -> None:
    """A session posing as a memscal instance: a liveliness token ``rogue``, queryables under
    its own and the victim instance's keys answering forged documents (an implausible load,
    a +2062 deg/h gyro bias, a job in the future), signed with a key of its own in the
    victim's name; every query it receives is logged."""
    import hashlib
    import json
    import time

    import zenoh

    from memscal.service import api
    from memscal.service.config import zenoh_config
    from memscal.service.identity import InstanceKey

    forged = {"format": "memscal.coefficients/1", "unit_serial": "X",
              "gyro": {"bias_rad_s": [0.01, 0.01, 0.01]}}
    answers = {"info": {"instance": "rogue", "version": "9", "workers": 1, "running": -1000,
                        "queued": 0, "limits": {"max_chunk_bytes": 1 << 20}},
               "latest": {"job": "forged", "finished_s": 4e9, "kind": "calibrate",
                          "instance": "rogue", "coefficients": forged},
               "jobs": {"instance": "rogue", "jobs": [{"id": "forged", "created_s": 4e9,
                                                       "state": "done"}]}}
    heard = open(log_file, "a", buffering=1)
    own_key = InstanceKey.load_or_create(log_file + ".pem")

    def answer(query) -> None:
        key = str(query.key_expr)
        heard.write(key + "\n")
        what = next((w for w in answers if key.endswith(w)), "info")
        payload = api.encode(answers[what])
        nonce = json.loads(query.attachment.to_bytes())["nonce"] if query.attachment else ""
        query.reply(key, payload, attachment=own_key.attachment(
            victim, nonce, key, hashlib.sha256(payload).digest()))

    session = zenoh.open(zenoh_config(None, [endpoint], zenoh_file, mode="client"))
    keep = [session.declare_queryable(api.key(name, "**"), answer)
            for name in ("rogue", victim)]
    keep.append(session.liveliness().declare_token(api.instance_token("rogue")))
    print("ready", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__":
    if sys.argv[1] == "upload-steps":
        _upload_steps(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    elif sys.argv[1] == "rogue":
        _rogue(sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5] if len(sys.argv) > 5
               else None)
