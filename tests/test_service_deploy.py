"""deploy/: every Zenoh configuration parses with the installed eclipse-zenoh, every service
configuration loads, and the single-host mTLS + access-control set-up (deploy/peer-mtls.json5
with certificates from deploy/make-certs.sh) works end to end with real processes: a laptop
certificate submits and fetches, an onboard certificate fetches but cannot submit, a client
without a certificate cannot connect, and a rogue posing as an instance with any
certificate but the service role's (onboard, laptop, an unlisted name) hears no query and
is seen by no client.

The systemd units pass `systemd-analyze verify` (with ExecStart pointed at binaries that
exist here). deploy/zenohd.json5 runs as the router of a service and its clients, in zenohd
when it is installed (else that case is skipped, or fails with MEMSCAL_REQUIRE_ZENOHD=1) and
always in a Python session in router mode. Not run here: the units under systemd and the
Containerfile.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from memscal.service.api import ServiceError
from memscal.service.client import Client
from memscal.service.config import load_config
from service_helpers import ROOT, ServiceProcess, short_drive, wait_for, write_drive

DEPLOY = ROOT / "deploy"


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_configurations_parse(path):
    import zenoh

    zenoh.Config.from_file(str(path))


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json")), ids=lambda p: p.name)
def test_service_configurations_load(path):
    cfg = load_config(path)
    assert cfg.zenoh_config and (DEPLOY / Path(cfg.zenoh_config).name).exists()


@pytest.mark.parametrize("unit,binary", [("zenohd.service", "/usr/local/bin/zenohd"),
                                         ("memscal@.service", "/opt/memscal/venv/bin/memscal")])
def test_systemd_units_verify(unit, binary, tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    import sys

    here = str(Path(sys.executable).with_name("memscal")) if "memscal" in binary else "/bin/true"
    name = unit.replace("@.", "@a.")
    path = tmp_path / name
    path.write_text((DEPLOY / "systemd" / unit).read_text().replace(binary, here))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def _localize(name: str, tls: Path, out: Path) -> Path:
    """A deploy/ JSON5 file with /etc/memscal/tls replaced by the test's certificates."""
    text = (DEPLOY / name).read_text().replace("/etc/memscal/tls", str(tls))
    path = out / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(["sh", str(DEPLOY / "make-certs.sh"), str(out), "localhost", "laptop",
                    "onboard", "mallory", "laptop2", "ops", "guest"], check=True,
                   capture_output=True)
    return out


def _client_config(certs: Path, tmp_path: Path, name: str) -> str:
    """deploy/client-laptop.json5 presenting the certificate of ``name``."""
    text = (DEPLOY / "client-laptop.json5").read_text().replace("/etc/memscal/tls", str(certs))
    path = tmp_path / f"client-{name}.json5"
    path.write_text(text.replace("laptop.pem", f"{name}.pem")
                    .replace("laptop-key.pem", f"{name}-key.pem"))
    return str(path)


ROGUE_NAMES = ("onboard", "laptop", "mallory")


def _start_rogues(endpoint: str, victim: str, certs: Path, tmp_path: Path) -> list:
    """A rogue (service_helpers.py rogue) per certificate name of ROGUE_NAMES, as Zenoh
    clients of endpoint posing as an instance and answering under the victim's keys."""
    import sys

    rogues = []
    for name in ROGUE_NAMES:
        cfg = _client_config(certs, tmp_path, name)
        heard = tmp_path / f"heard-{name}.log"
        heard.touch()
        proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "service_helpers.py"),
                                 "rogue", endpoint, victim, str(heard), cfg],
                                stdout=subprocess.PIPE, text=True)
        rogues.append((name, proc, heard))
    for name, proc, _ in rogues:
        assert proc.stdout.readline().strip() == "ready", name
    return rogues


def _assert_rogues_unheard(rogues: list, client: Client, victim: str) -> None:
    assert client.instances() == [victim]
    assert "forged" not in {j["id"] for j in client.jobs()}
    for name, proc, heard in rogues:
        proc.kill()
        proc.wait()
        assert heard.read_text() == "", (name, heard.read_text())


def test_mtls_and_access_control(certs, tmp_path):
    svc_cfg = _localize("peer-mtls.json5", certs, tmp_path)
    svc = ServiceProcess(tmp_path / "data", instance="svc-tls", scheme="tls", host="localhost",
                         config={"zenoh_config": str(svc_cfg)})
    laptop_cfg = str(_localize("client-laptop.json5", certs, tmp_path))
    onboard_cfg = str(_localize("client-onboard.json5", certs, tmp_path))
    log = write_drive(tmp_path / "tls.mcap", short_drive(60.0, 60.0), "SIM-TLS")
    rogues = []
    try:
        svc.start()
        rogues = _start_rogues(svc.endpoint, "svc-tls", certs, tmp_path)
        with Client([svc.endpoint], laptop_cfg, timeout_s=30) as laptop:
            wait_for(lambda: "svc-tls" in laptop.instances(), 10, "the instance over TLS")
            job = laptop.submit(log, "SIM-TLS")
            assert laptop.wait(job["id"], timeout_s=60)["state"] == "done"
            assert laptop.latest("SIM-TLS")["job"] == job["id"]
            _assert_rogues_unheard(rogues, laptop, "svc-tls")
        with Client([svc.endpoint], onboard_cfg, timeout_s=3) as onboard:
            assert onboard.latest("SIM-TLS")["job"] == job["id"]
            with pytest.raises(ServiceError) as denied:   # access control drops the query
                onboard.submit_stored(job["log_sha256"], "SIM-TLS", instance="svc-tls")
            assert denied.value.code == "no_service"
            with pytest.raises(ServiceError) as denied:   # (allowed, it would be not_active)
                onboard.cancel(job["id"])
            assert denied.value.code == "no_service"
            assert onboard.status(job["id"])["state"] == "done"
        # TLS without a client certificate: mTLS refuses the session
        plain = tmp_path / "no-cert.json5"
        plain.write_text(json.dumps({"mode": "client", "scouting": {"multicast": {
            "enabled": False}}, "transport": {"link": {"tls": {
                "root_ca_certificate": str(certs / "ca.pem")}}}}))
        with pytest.raises(ServiceError) as refused:
            with Client([svc.endpoint], str(plain), timeout_s=3) as c:
                c.info("svc-tls")
        assert refused.value.code in ("unreachable", "no_service")
    finally:
        for _, proc, _ in rogues:
            proc.kill()
        svc.stop()


def test_roles_and_ownership(certs, tmp_path):
    """Roles bound to certificate names in the service's configuration: a submitter's job
    cannot be cancelled by another submitter, only by itself or an operator; a certificate
    the access control admits but the roles do not name may not even read."""
    svc_cfg = _localize("peer-mtls.json5", certs, tmp_path)
    svc_cfg.write_text(svc_cfg.read_text().replace(
        'cert_common_names: ["laptop", "onboard", "ops"]',
        'cert_common_names: ["laptop", "onboard", "ops", "laptop2", "guest"]'))
    roles = {"laptop": "submitter", "laptop2": "submitter", "ops": "operator",
             "onboard": "reader"}
    svc = ServiceProcess(tmp_path / "data", instance="svc-roles", scheme="tls",
                         host="localhost",
                         config={"zenoh_config": str(svc_cfg), "roles": roles})
    log = write_drive(tmp_path / "roles.mcap", short_drive(600.0, 120.0), "SIM-ROLES")
    clients = {}
    try:
        svc.start()
        for name in ("laptop", "laptop2", "ops", "guest"):
            clients[name] = Client([svc.endpoint], _client_config(certs, tmp_path, name),
                                   timeout_s=20)
        laptop, other, ops = clients["laptop"], clients["laptop2"], clients["ops"]
        wait_for(lambda: "svc-roles" in laptop.instances(), 10, "the instance over TLS")
        running = laptop.submit(log, "SIM-ROLES")
        queued = laptop.submit_stored(running["log_sha256"], "SIM-ROLES", instance="svc-roles")
        assert laptop.status(queued["id"])["owner"] == "laptop"
        from memscal.service import api

        mismatch = {"log_sha256": running["log_sha256"], "unit": "OTHER-UNIT",
                    "allow_unit_mismatch": True}
        with pytest.raises(ServiceError) as denied:    # another unit's latest: operators only
            laptop._request(api.key("svc-roles", "submit"), payload=mismatch)
        assert denied.value.code == "forbidden" and "operator" in str(denied.value)
        with pytest.raises(ServiceError) as denied:
            other.cancel(running["id"])
        assert denied.value.code == "forbidden" and "'laptop'" in str(denied.value)
        assert ops.cancel(queued["id"])["state"] == "cancelled"
        assert laptop.cancel(running["id"])["state"] == "cancelled"
        with pytest.raises(ServiceError) as denied:
            clients["guest"].status(running["id"])
        assert denied.value.code == "forbidden" and "no role" in str(denied.value)
    finally:
        for c in clients.values():
            c.close()
        svc.stop()


def _zenohd() -> str:
    """The zenohd binary; skipped (or failed with MEMSCAL_REQUIRE_ZENOHD=1, as in CI) when
    it is not installed."""
    import os

    found = shutil.which("zenohd") or next(
        (str(p) for p in [Path.home() / ".cargo" / "bin" / "zenohd"] if p.exists()), None)
    if found is None:
        msg = ("zenohd is not installed (cargo install zenohd --version 1.10.2 --locked, "
               "about 8 minutes)")
        if os.environ.get("MEMSCAL_REQUIRE_ZENOHD"):
            pytest.fail(msg + " but MEMSCAL_REQUIRE_ZENOHD is set")
        pytest.skip(msg + "; set MEMSCAL_REQUIRE_ZENOHD=1 to make this a failure")
    return found


#: A Zenoh router in a Python process: the same zenoh 1.10.2 routing and access control as
#: zenohd, without its plugins (memscal needs none), so deploy/zenohd.json5 is exercised
#: here even where zenohd is not built.
PY_ROUTER = ("import sys, time, zenoh\n"
             "s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))\n"
             "while True: time.sleep(3600)\n")


@pytest.mark.parametrize("router_kind", ["python-router", "zenohd"])
def test_service_behind_router_with_mtls(router_kind, certs, tmp_path):
    """deploy/zenohd.json5 as the router (mTLS, access control), a service instance as a
    Zenoh client of it (deploy/service-router.json5), laptop and onboard clients connected
    to the router only. The router is zenohd, or a Python session in router mode."""
    import socket
    import sys

    cmd = ([_zenohd(), "-c"] if router_kind == "zenohd"
           else [sys.executable, "-c", PY_ROUTER])
    port = ServiceProcess(tmp_path / "unused").port
    router_ep = f"tls/localhost:{port}"
    router_cfg = _localize("zenohd.json5", certs, tmp_path)
    router_cfg.write_text(router_cfg.read_text().replace('"tls/0.0.0.0:7447"',
                                                         json.dumps(router_ep)))
    svc_cfg = _localize("service-router.json5", certs, tmp_path)
    text = svc_cfg.read_text()
    start = text.index('["tls/router-a')
    svc_cfg.write_text(text[:start] + json.dumps([router_ep]) + text[text.index("]", start) + 1:])
    log = open(tmp_path / "zenohd.log", "wb")
    router = subprocess.Popen([*cmd, str(router_cfg)], stdout=log, stderr=log,
                              start_new_session=True)
    svc = ServiceProcess(tmp_path / "data", instance="svc-routed", scheme=None,
                         config={"zenoh_config": str(svc_cfg)})
    try:
        def accepting():
            assert router.poll() is None, (tmp_path / "zenohd.log").read_text()
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0

        wait_for(accepting, 30, "zenohd to listen")
        svc.start()
        rogues = _start_rogues(router_ep, "svc-routed", certs, tmp_path)
        logf = write_drive(tmp_path / "routed.mcap", short_drive(60.0, 60.0), "SIM-ROUTED")
        laptop_cfg = str(_localize("client-laptop.json5", certs, tmp_path))
        with Client([router_ep], laptop_cfg, timeout_s=30) as laptop:
            wait_for(lambda: "svc-routed" in laptop.instances(), 15, "the instance via zenohd")
            job = laptop.submit(logf, "SIM-ROUTED")
            assert laptop.wait(job["id"], timeout_s=90)["state"] == "done"
            assert laptop.latest("SIM-ROUTED")["job"] == job["id"]
            _assert_rogues_unheard(rogues, laptop, "svc-routed")
        onboard_cfg = str(_localize("client-onboard.json5", certs, tmp_path))
        with Client([router_ep], onboard_cfg, timeout_s=3) as onboard:
            assert onboard.latest("SIM-ROUTED")["job"] == job["id"]
            with pytest.raises(ServiceError) as denied:    # the router drops the query
                onboard.submit_stored(job["log_sha256"], "SIM-ROUTED", instance="svc-routed")
            assert denied.value.code == "no_service"
            assert [j["id"] for j in onboard.jobs()] == [job["id"]]   # nothing submitted
    finally:
        svc.stop()
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
        log.close()
