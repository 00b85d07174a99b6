"""Service configuration: defaults, a JSON file (``memscal serve --config FILE``) and the
Zenoh session configuration of service and client.

The embedded default is a Zenoh peer listening on tcp/127.0.0.1:7447 with multicast
scouting off, data in ./memscal-data, one worker process. ``zenoh_config`` names a Zenoh
JSON5 configuration file (TLS/mTLS, access control, routers: deploy/); ``listen`` and
``connect``, when set, override its endpoints.

Public names: ServiceConfig, load_config, zenoh_config, serving_guard, DEFAULT_ENDPOINT.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, fields

from memscal.errors import MemscalError
from memscal.jsonfile import read_json

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Roles, each allowed what the one before it is: read (status, results, units), submit
#: (upload, submit, cancel its own jobs), operate (cancel any job).
ROLES = ("reader", "submitter", "operator")
MIB = 1 << 20
#: Values of ServiceConfig.worker_priority.
WORKER_PRIORITIES = ("idle", "nice")


@dataclass
class ServiceConfig:
    data_dir: str = "memscal-data"
    listen: list[str] | None = None        # None: the zenoh_config file's, else DEFAULT_ENDPOINT
    connect: list[str] | None = None       # None: the zenoh_config file's, else none
    zenoh_config: str | None = None        # Zenoh JSON5 file (TLS, ACL, routers)
    workers: int = 1                       # jobs solving at once (GTSAM uses ~1 core each)
    # CPU priority of the workers against the service's own threads: "idle" (Linux
    # SCHED_IDLE: any other task preempts a solve at once, so queries wait for no solve;
    # a solve then gets only the CPU nothing else wants), or "nice" (nice 10: solves keep
    # about a tenth of a busy core, queries may wait a scheduler tick behind them)
    worker_priority: str = "idle"
    # CPUs the workers may run on (Linux CPU numbers); None: every CPU. CPUs left out stay
    # for the service's query answers and local clients: their latency then no longer
    # depends on the solves, which share the CPUs listed
    worker_cpus: list[int] | None = None
    max_queue: int = 100                   # queued + running jobs accepted
    max_chunk_bytes: int = 8 * MIB         # one upload chunk (< Zenoh max_message_size)
    max_upload_bytes: int = 4096 * MIB     # one log
    max_attempts: int = 3                  # runs of a job interrupted by a service crash
    progress_interval_s: float = 0.5       # least time between progress publications
    worker_recycle_mb: int = 800           # a worker holding more after a job is replaced
    upload_expiry_s: float = 7 * 86400.0   # an unfinished upload idle this long is deleted
    identity_key: str | None = None        # Ed25519 PEM signing answers; None: <data>/identity.pem
    trust_self: bool = True                # add this instance's key to the local trust list
    # certificate common name -> role (reader | submitter | operator); None: no roles, every
    # session may do everything (the embedded default, one user's host)
    roles: dict[str, str] | None = None
    client_ca: str | None = None           # CA of client certificates; None: zenoh_config's
    # with roles: jobs one requester may have queued or running (None: max_queue // 4), and
    # bytes of its unfinished uploads (None: 2 max_upload_bytes)
    max_queue_per_owner: int | None = None
    max_uploading_bytes_per_owner: int | None = None
    # where jobs, units, upload sessions and result metadata live: None (SQLite in
    # data_dir, this instance's alone) or postgresql://user@host:port/db (shared by a
    # cluster of instances; memscal.service.stores)
    store: str | None = None
    # where logs and results are kept: None (data_dir), a shared folder, or
    # s3://bucket/prefix (any S3-compatible store; memscal.service.blobstore)
    blobs: str | None = None
    # a running job's lease in the store, renewed by its instance every lease_s / 3: an
    # instance that stops renewing (killed) loses its jobs to the others after lease_s
    lease_s: float = 30.0
    # host:port of an HTTP endpoint with /metrics (Prometheus text), /ready (the store
    # answers) and /live; None: none (the Zenoh key <instance>/metrics answers anyway)
    metrics_listen: str | None = None

    def check(self) -> ServiceConfig:
        ints = {"workers": 1, "max_queue": 1, "max_chunk_bytes": 1024, "max_upload_bytes": 1024,
                "max_attempts": 1, "worker_recycle_mb": 0, "max_queue_per_owner": 1,
                "max_uploading_bytes_per_owner": 1024}
        for name, low in ints.items():
            v = getattr(self, name)
            if v is None and name.endswith("_per_owner"):
                continue
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise MemscalError(f"service configuration: {name} must be an integer >= "
                                   f"{low}, got {v!r}")
        if not isinstance(self.trust_self, bool):
            raise MemscalError(f"service configuration: trust_self must be true or false, got "
                               f"{self.trust_self!r}")
        if self.roles is not None and (not isinstance(self.roles, dict) or not all(
                isinstance(k, str) and v in ROLES for k, v in self.roles.items())):
            raise MemscalError(f"service configuration: roles must map certificate common "
                               f"names to one of {', '.join(ROLES)}, got {self.roles!r}")
        for name in ("upload_expiry_s", "lease_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not v > 0:
                raise MemscalError(f"service configuration: {name} must be a number > 0 "
                                   f"(seconds), got {v!r}")
        if self.worker_priority not in WORKER_PRIORITIES:
            raise MemscalError(f"service configuration: worker_priority must be one of "
                               f"{', '.join(WORKER_PRIORITIES)}, got {self.worker_priority!r}")
        if self.worker_cpus is not None:
            import os

            have = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
            v = self.worker_cpus
            if (not isinstance(v, list) or not v or not all(
                    isinstance(c, int) and not isinstance(c, bool) for c in v)
                    or (have is not None and not set(v) <= set(have))):
                raise MemscalError(f"service configuration: worker_cpus must be a non-empty "
                                   f"list of this host's CPU numbers {have}, got {v!r}")
        for name in ("store", "blobs", "metrics_listen"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise MemscalError(f"service configuration: {name} must be a non-empty "
                                   f"string or null, got {v!r}")
        for name in ("listen", "connect"):
            v = getattr(self, name)
            if v is None:
                continue
            if not isinstance(v, list) or not all(isinstance(e, str) and "/" in e for e in v):
                raise MemscalError(f"service configuration: {name} must be a list of Zenoh "
                                   f"endpoints like {DEFAULT_ENDPOINT!r}, got {v!r}")
        return self

    def owner_quotas(self) -> tuple[int | None, int | None]:
        """(jobs, unfinished upload bytes) one requester may have; (None, None) without
        roles (no requester is known)."""
        if self.roles is None:
            return None, None
        jobs = self.max_queue_per_owner or max(1, self.max_queue // 4)
        return jobs, self.max_uploading_bytes_per_owner or 2 * self.max_upload_bytes

    def endpoints(self) -> tuple[list[str] | None, list[str] | None]:
        """(listen, connect) to set on the Zenoh configuration; None keeps the file's."""
        listen = self.listen
        if listen is None and not self.zenoh_config:
            listen = [DEFAULT_ENDPOINT]
        return listen, self.connect


def load_config(path: str | os.PathLike | None) -> ServiceConfig:
    """ServiceConfig from a JSON file of ServiceConfig fields (unknown keys are an error)."""
    if path is None:
        return ServiceConfig().check()
    doc = read_json(path, "service configuration")
    if not isinstance(doc, dict):
        raise MemscalError(f"{path}: the service configuration must be a JSON object")
    known = {f.name for f in fields(ServiceConfig)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise MemscalError(f"{path}: unknown configuration key(s) {', '.join(unknown)}; "
                           f"known: {', '.join(sorted(known))}")
    try:
        return ServiceConfig(**doc).check()
    except MemscalError as exc:
        raise MemscalError(f"{path}: {exc}") from None


def serving_guard() -> dict:
    """Zenoh access control of a service session on the embedded default (no Zenoh file):
    no session reaching it over any of this host's interfaces may declare a queryable or
    a liveliness token under memscal/**, so nobody else can pose as an instance to the
    clients it serves (answer their queries, receive their uploads, appear in ``jobs``).
    Several instances on the embedded default therefore meet through a router (each
    instance a client of it), not as peers of one another; deploy/ configures certificate
    roles instead."""
    import socket

    return {"enabled": True, "default_permission": "allow",
            "rules": [{"id": "only this instance serves", "permission": "deny",
                       "flows": ["ingress"], "messages": ["declare_queryable",
                                                          "liveliness_token"],
                       "key_exprs": ["memscal/**"]}],
            "subjects": [{"id": "every remote session",
                          "interfaces": [name for _, name in socket.if_nameindex()]}],
            "policies": [{"rules": ["only this instance serves"],
                          "subjects": ["every remote session"]}]}


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None,
                 file: str | None = None, mode: str = "peer"):
    """A zenoh.Config: ``file`` (Zenoh JSON5) if given, else defaults with multicast scouting
    off; then ``mode``, ``listen`` and ``connect`` endpoints if given."""
    import zenoh

    try:
        cfg = zenoh.Config.from_file(file) if file else zenoh.Config()
    except Exception as exc:  # zenoh reports file and parse errors as ZError
        raise MemscalError(f"{file}: invalid Zenoh configuration: {exc}") from None
    if not file:
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("mode", json.dumps(mode))
    try:
        if listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except Exception as exc:
        raise MemscalError(f"invalid Zenoh endpoint in {listen or connect}: {exc}") from None
    return cfg
