"""Python client of the calibration service (docs/api.md).

    with Client(["tcp/127.0.0.1:7447"]) as c:
        job = c.submit("drive.mcap", unit="SN123", progress=Progress("upload"))
        final = c.wait(job["id"], progress=Progress("job"))
        coeffs = c.latest("SN123")["coefficients"]      # coefficients document, SI

Uploads go to one instance (the least busy one found by liveliness, or ``instance``); job
and unit queries go to every instance (``memscal/v1/*/...``) and the one that knows the job
answers. Every error reply raises :class:`memscal.service.api.ServiceError` with the
service's message.

Only instances in the trust list are believed (memscal.service.identity): every query
carries a fresh nonce, every answer and progress sample must carry a valid signature of a
trusted instance's key, and unverified ones are dropped (an error ``untrusted`` when
nothing else answered). An instance reporting an implausible load is not picked.

Public names: Client, file_sha256.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson

from memscal.service import api
from memscal.service.api import ServiceError
from memscal.service.config import DEFAULT_ENDPOINT, MIB, zenoh_config
from memscal.service.identity import NONCE_BYTES, ClientIdentity, TrustList
from memscal.service.logstore import file_sha256, sha256_hex

FINAL_STATES = ("done", "failed", "cancelled")


def _decode_reply(payload: bytes) -> Any:
    """A reply's JSON (orjson: a coefficients document with its covariance parses in a
    sixth of the time of the json module); a non-standard document (NaN) through json;
    the raw bytes if it is no JSON at all."""
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        pass
    try:
        return json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return payload


def _once(rows: list[dict], key: Callable[[dict], Any]) -> list[dict]:
    """``rows`` without repeats of the same ``key(row)`` (where every instance of a shared
    store was asked, each answers with the same rows); the first answer's row is kept."""
    seen: set = set()
    out = []
    for r in rows:
        if key(r) not in seen:
            seen.add(key(r))
            out.append(r)
    return out


def _plausible_load(info: dict) -> bool:
    """An info reply whose load figures an instance could report: integer workers >= 1,
    0 <= running <= workers, queued >= 0."""
    def count(name):
        v = info.get(name)
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    workers, running, queued = count("workers"), count("running"), count("queued")
    return (workers is not None and workers >= 1 and running is not None
            and 0 <= running <= workers and queued is not None and queued >= 0)


class Client:
    """A Zenoh client session to memscal services (``connect``: endpoints of a service or
    router; ``zenoh_config``: a Zenoh JSON5 file, e.g. with TLS; ``trust``: a trust list or
    its path, default memscal.service.identity.default_trust_path())."""

    def __init__(self, connect: list[str] | None = None, zenoh_config_file: str | None = None,
                 timeout_s: float = 60.0, instance: str | None = None,
                 trust: TrustList | str | os.PathLike | None = None):
        import zenoh

        self.trust = trust if isinstance(trust, TrustList) else TrustList(trust)
        # the certificate the session presents also signs each query (who asks)
        self.identity = ClientIdentity.from_zenoh_config(zenoh_config_file)
        self.untrusted: set[str] = set()   # instances whose answers were dropped
        # the instances alive and their stores, kept by liveliness subscribers once looked
        # up (_live): a read then costs one round trip, not three
        self._tokens_lock = threading.Lock()
        self._alive: set[str] = set()          # instance tokens seen, trusted or not
        self._store_of: dict[str, str] = {}    # instance -> its store (store tokens)
        self._watchers: list = []
        self._seeded = False
        self.connect = list(connect or [DEFAULT_ENDPOINT])
        self.timeout_s = timeout_s
        self.instance = instance
        cfg = zenoh_config(None, self.connect, zenoh_config_file, mode="client")
        try:
            self.session = zenoh.open(cfg)
        except Exception as exc:
            why = str(exc).split("  at /", 1)[0]       # drop zenoh's source location
            raise ServiceError(f"cannot reach a Zenoh peer or router at "
                               f"{', '.join(self.connect)}: {why}", "unreachable") from None

    def close(self) -> None:
        self._watchers.clear()
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ transport
    def _get(self, key: str, params: dict | None = None, payload: bytes | None = None,
             timeout_s: float | None = None, first_ok: bool = False
             ) -> list[tuple[bool, Any]]:
        """The replies of every instance (``first_ok``: up to the first verified
        successful one, without waiting for the others: instances sharing a store, or
        one slower than the rest, then do not hold the answer up)."""
        self.untrusted = set()
        return self._collect(*self._send(key, params, payload, timeout_s), first_ok)

    def _send(self, key: str, params: dict | None = None, payload: bytes | None = None,
              timeout_s: float | None = None):
        """Send a query; returns (its reply channel, its nonce) for ``_collect`` (several
        queries may be in flight at once)."""
        import zenoh

        selector = key + ("?" + ";".join(f"{k}={v}" for k, v in params.items())
                          if params else "")
        nonce = secrets.token_hex(NONCE_BYTES)
        att = {"nonce": nonce}
        if self.identity is not None:
            att.update(self.identity.fields(nonce, key, payload or b""))
        replies = self.session.get(
            selector, payload=payload, timeout=timeout_s or self.timeout_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
            congestion_control=zenoh.CongestionControl.BLOCK,
            attachment=json.dumps(att).encode())
        return replies, nonce

    def _collect(self, replies, nonce: str, first_ok: bool = False
                 ) -> list[tuple[bool, Any]]:
        """The verified replies of a query sent by ``_send``."""
        out = []
        for r in replies:
            if r.ok is not None:
                data = r.ok.payload.to_bytes()
                if self._verified(r.ok, nonce, data):
                    out.append((True, _decode_reply(data)))
                    if first_ok:
                        break
            else:
                out.append((False, _decode_reply(r.err.payload.to_bytes())))
        return out

    def _verified(self, sample, nonce: str, data: bytes) -> bool:
        """Whether a reply or publication is signed by a trusted instance; an unverified
        one is remembered by the instance it claims (its key's second level)."""
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        key = str(sample.key_expr)
        if self.trust.verify(att, nonce, key, data):
            return True
        try:
            claimed = str(json.loads(att)["instance"])
        except (TypeError, ValueError, KeyError):
            claimed = key.split("/")[2] if key.count("/") >= 2 else key
        self.untrusted.add(claimed)
        return False

    def _request(self, key: str, params: dict | None = None, payload: Any = None,
                 timeout_s: float | None = None) -> Any:
        """The first successful reply; else ServiceError of the first error reply."""
        if payload is not None and not isinstance(payload, bytes):
            payload = api.encode(payload)
        replies = self._get(key, params, payload, timeout_s, first_ok=True)
        for ok, body in replies:
            if ok:
                return body
        if not replies and self.untrusted:
            raise self._untrusted_error(key)
        if not replies:
            raise ServiceError(f"no memscal service answered {key} within "
                               f"{timeout_s or self.timeout_s:.0f} s (connect "
                               f"{', '.join(self.connect)}; is `memscal serve` running?)",
                               "no_service")
        raise self._error(replies)

    @staticmethod
    def _error(replies: list[tuple[bool, Any]]) -> ServiceError:
        # prefer an instance's specific answer over "unknown job" from the others
        errs = [b for ok, b in replies if not ok]
        errs.sort(key=lambda b: isinstance(b, dict) and b.get("code") in
                  ("unknown_job", "unknown_unit"))
        body = errs[0]
        if isinstance(body, dict):
            return ServiceError(body.get("error", str(body)), body.get("code", "error"),
                                body.get("detail"))
        text = body.decode(errors="replace") if isinstance(body, bytes) else str(body)
        return ServiceError(f"service error: {text}", "transport")

    def _untrusted_error(self, key: str) -> ServiceError:
        return ServiceError(f"{key}: the only answers were not signed by an instance of the "
                            f"trust list {self.trust.path} (claiming to be "
                            f"{', '.join(sorted(self.untrusted))}): refused. If the instance "
                            "is yours, add it with `memscal trust add ID KEY` (its "
                            "`memscal serve` log prints both)", "untrusted")

    def _all(self, key: str, params: dict | None = None) -> list[dict]:
        """Successful replies of every instance (errors of instances that do not know the
        subject ignored unless nobody answered successfully)."""
        replies = self._get(key, params)
        good = [b for ok, b in replies if ok]
        if not replies and self.untrusted:
            raise self._untrusted_error(key)
        if good or not replies:
            return good
        raise self._error(replies)

    def _each_store(self, key_of: Callable[[str], str], params: dict | None = None
                    ) -> list[dict]:
        """Successful replies of one instance per store, like ``_all``: instances sharing a
        store (memscal.service.stores) answer alike, so a cluster's every instance need not
        be asked. The live instances and their stores come from liveliness tokens (``_live``:
        answered by Zenoh, not by the services); one instance of
        each store is picked at random, so that the queries spread. An instance without a
        store token is a store of its own. Where a picked instance does not answer, every
        instance is asked."""
        import random

        groups: dict[str, list[str]] = {}
        for i in self._live():
            groups.setdefault(self._store_of.get(i, i), []).append(i)
        if not groups:
            return self._all(key_of(api.ANY), params)
        picks = [random.choice(g) for g in groups.values()]
        self.untrusted = set()
        sent = [self._send(key_of(p), params) for p in picks]
        answers = [self._collect(*s) for s in sent]
        replies = [r for a in answers for r in a]
        silent = [p for p, a in zip(picks, answers, strict=True) if not a]
        if silent:                               # gone: look up again, ask everyone
            with self._tokens_lock:
                self._alive.difference_update(silent)
            self._seeded = False
            return self._all(key_of(api.ANY), params)
        good = [b for ok, b in replies if ok]
        if good:
            return good
        raise self._error(replies)

    def _first(self, key_of: Callable[[str], str]) -> Any:
        """The first successful reply of ``_each_store``; ServiceError ``no_service`` where
        nobody answered (as ``_request``)."""
        found = self._each_store(key_of)
        if not found:
            raise ServiceError(f"no memscal service answered {key_of(api.ANY)} within "
                               f"{self.timeout_s:.0f} s (connect {', '.join(self.connect)}; "
                               "is `memscal serve` running?)", "no_service")
        return found[0]

    def _live(self) -> list[str]:
        """The trusted instances alive, with ``_store_of`` from the store tokens. Looked up
        once (liveliness queries, answered by Zenoh), then kept current by liveliness
        subscribers, so a read costs no extra round trip; looked up again where a picked
        instance did not answer (``_each_store``). The first lookup comes before the
        subscribers: a liveliness query right after a subscriber's declaration is answered
        from the session's own token table, still empty then; the subscribers' history
        adds what appeared between the two."""
        if not self._seeded:
            alive = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                     for r in self.session.liveliness().get(api.INSTANCE_TOKENS, timeout=5.0)
                     if r.ok is not None}
            stores = {}
            for r in self.session.liveliness().get(api.STORE_TOKENS, timeout=5.0):
                if r.ok is not None:
                    _, store, inst = str(r.ok.key_expr).rsplit("/", 2)
                    stores[inst] = store
            with self._tokens_lock:
                self._alive |= alive
                self._store_of.update(stores)
            self._seeded = True
        if not self._watchers:
            for keys, on in ((api.INSTANCE_TOKENS, self._on_instance_token),
                             (api.STORE_TOKENS, self._on_store_token)):
                self._watchers.append(self.session.liveliness().declare_subscriber(
                    keys, on, history=True))
        with self._tokens_lock:
            return sorted(i for i in self._alive if i in self.trust.instances)

    def _on_instance_token(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._tokens_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(name)
            else:
                self._alive.add(name)

    def _on_store_token(self, sample) -> None:
        import zenoh

        _, store, inst = str(sample.key_expr).rsplit("/", 2)
        with self._tokens_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                if self._store_of.get(inst) == store:
                    del self._store_of[inst]
            else:
                self._store_of[inst] = store

    # ------------------------------------------------------------------ instances
    def instances(self) -> list[str]:
        """Ids of the trusted service instances alive (the liveliness view of ``_live``; a
        token of an instance not in the trust list is ignored and kept in ``untrusted``).
        Not a liveliness query of its own: once the subscribers exist, such a query can be
        answered from the session's token table before their history has filled it (seen
        under load: no instance listed while one served)."""
        live = self._live()
        with self._tokens_lock:
            self.untrusted = {i for i in self._alive if i not in self.trust.instances}
        return live

    def info(self, instance: str | None = None) -> dict:
        return self._request(api.key(instance or self.instance or api.ANY, "info"))

    def metrics(self, instance: str) -> str:
        """An instance's Prometheus text (memscal.service.metrics)."""
        body = self._request(api.key(instance, "metrics"))
        return body.decode() if isinstance(body, bytes) else str(body)

    def pick_instance(self) -> str:
        """The instance to upload to: ``instance`` if set, else the least busy one."""
        if self.instance:
            return self.instance
        infos = [d for d in self._all(api.key(api.ANY, "info")) if _plausible_load(d)]
        if not infos and self.untrusted:
            raise self._untrusted_error(api.key(api.ANY, "info"))
        if not infos:
            raise ServiceError(f"no memscal service found (connect "
                               f"{', '.join(self.connect)}; is `memscal serve` running?)",
                               "no_service")
        best = min(infos, key=lambda d: (d["running"] + d["queued"]) / d["workers"])
        return best["instance"]

    # ------------------------------------------------------------------ upload
    def upload(self, path: str | os.PathLike, kind: str = "log", chunk_bytes: int = MIB,
               instance: str | None = None,
               progress: Callable[[str, float], None] | None = None,
               on_chunk: Callable[[int], None] | None = None) -> dict:
        """Upload a file (resumes a partial upload of the same content; a file already
        stored is not sent again). Returns the finish reply plus ``instance`` and
        ``resumed_from`` (bytes already on the service when this upload began)."""
        path = Path(path)
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise ServiceError(f"{path}: cannot read ({exc.strerror})", "local") from None
        inst = instance or self.pick_instance()
        # the service's transport drops a message over its chunk limit unanswered
        limit = self._request(api.key(inst, "info")).get("limits", {}).get("max_chunk_bytes")
        if isinstance(limit, int) and limit > 0:
            chunk_bytes = min(chunk_bytes, limit)
        sha = file_sha256(path)
        begin = self._request(api.key(inst, "upload", "begin"),
                              payload={"sha256": sha, "size": size, "kind": kind,
                                       "name": path.name})
        offset = start = int(begin["offset"])
        report = progress or (lambda phase, frac: None)
        chunk_key = api.key(inst, "upload", sha, "chunk")
        with open(path, "rb") as fh:
            retries = 0
            while not begin["complete"] and offset < size:
                report("upload", offset / size)
                fh.seek(offset)
                data = fh.read(chunk_bytes)
                try:
                    reply = self._request(chunk_key, {"offset": offset,
                                                      "sha256": sha256_hex(data)}, data)
                except ServiceError as exc:
                    retries += 1
                    if retries > 5 or exc.code not in ("offset", "checksum", "transport"):
                        raise
                    if exc.code == "offset":      # another client sends the same content
                        offset = int(exc.detail["offset"])
                    continue
                retries = 0
                offset = int(reply["offset"])
                if on_chunk is not None:
                    on_chunk(offset)
        report("check", 1.0 if begin["complete"] else offset / size)
        done = self._request(api.key(inst, "upload", sha, "finish"))
        report("uploaded", 1.0)
        return {**done, "instance": inst, "resumed_from": start}

    # ------------------------------------------------------------------ jobs
    def submit(self, path: str | os.PathLike, unit: str, options: dict | None = None,
               kind: str = "calibrate", estimates: str | os.PathLike | None = None,
               progress: Callable[[str, float], None] | None = None,
               chunk_bytes: int = MIB) -> dict:
        """Upload a log (and estimates) and submit a job; returns the job's status."""
        up = self.upload(path, "log", chunk_bytes, progress=progress)
        return self.submit_stored(up["sha256"], unit, options, kind, estimates,
                                  instance=up["instance"])

    def submit_stored(self, log_sha256: str, unit: str, options: dict | None = None,
                      kind: str = "calibrate", estimates: str | os.PathLike | None = None,
                      instance: str | None = None) -> dict:
        """Submit a job for a log already stored on ``instance``."""
        inst = instance or self.pick_instance()
        req = {"log_sha256": log_sha256, "unit": unit, "options": options or {}, "kind": kind}
        if estimates is not None:
            req["estimates_sha256"] = self.upload(estimates, "estimates",
                                                  instance=inst)["sha256"]
        return self._request(api.key(inst, "submit"), payload=req)

    def status(self, job_id: str) -> dict:
        return self._first(lambda i: api.job_key(i, job_id, "status"))

    def result(self, job_id: str) -> dict:
        """Coefficients document of a done job (docs/coefficients.md)."""
        return self._first(lambda i: api.job_key(i, job_id, "result"))

    def compare_report(self, job_id: str) -> dict:
        """Comparison document of a done compare job (docs/compare.md)."""
        return self._first(lambda i: api.job_key(i, job_id, "compare"))

    def cancel(self, job_id: str) -> dict:
        return self._request(api.job_key(api.ANY, job_id, "cancel"))

    def wait(self, job_id: str, progress: Callable[[str, float], None] | None = None,
             on_update: Callable[[dict], None] | None = None, timeout_s: float | None = None,
             poll_s: float = 2.0, gone_s: float = 120.0) -> dict:
        """Follow a job until it ends: progress publications as they arrive, plus a status
        query every ``poll_s`` (a publication missed or a service restarted). A service that
        does not answer for up to ``gone_s`` (restarting after a crash: it re-runs the job) is
        waited for. Returns the final status."""
        woke = threading.Event()
        last: dict[str, Any] = {}

        def on_sample(sample) -> None:
            data = sample.payload.to_bytes()
            if not self._verified(sample, "", data):
                return
            doc = _decode_reply(data)
            if isinstance(doc, dict):
                last.update(doc)
                if progress is not None and doc.get("fraction") is not None:
                    progress(doc.get("phase", ""), doc["fraction"])
                if on_update is not None:
                    on_update(doc)
                if doc.get("state") in FINAL_STATES:
                    woke.set()

        sub = self.session.declare_subscriber(api.job_key(api.ANY, job_id, "progress"),
                                              on_sample)
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        answered = time.monotonic()
        try:
            while True:
                try:
                    status = self.status(job_id)
                    answered = time.monotonic()
                except ServiceError as exc:
                    if exc.code != "no_service" or time.monotonic() - answered > gone_s:
                        raise
                    woke.wait(poll_s)
                    continue
                if status["state"] in FINAL_STATES:
                    return status
                if progress is not None and not last:
                    progress(status["phase"] or status["state"], status["fraction"] or 0.0)
                if t_end is not None and time.monotonic() > t_end:
                    raise ServiceError(f"job {job_id} still {status['state']} after "
                                       f"{timeout_s:.0f} s", "timeout")
                woke.wait(poll_s)
        finally:
            sub.undeclare()

    def jobs(self, state: str | None = None, unit: str | None = None,
             limit: int = 100) -> list[dict]:
        """Jobs of every instance, newest first (once each: instances sharing a store
        all list its jobs)."""
        params = {k: v for k, v in (("state", state), ("unit", unit), ("limit", limit))
                  if v is not None}
        out = _once([j for d in self._each_store(lambda i: api.key(i, "jobs"), params)
                     for j in d["jobs"]], lambda j: j["id"])
        return sorted(out, key=lambda j: j["created_s"], reverse=True)[:limit]

    def units(self) -> list[dict]:
        """Units of every store: one row per unit and instance, where instances that
        share a store (the same counts and latest job) give one row."""
        return _once([dict(u, instance=d["instance"])
                      for d in self._each_store(lambda i: api.key(i, "units"))
                      for u in d["units"]],
                     lambda u: (u["unit"], u["jobs"], u["done"], u["latest_job"]))

    def latest(self, unit: str) -> dict:
        """The newest result of a unit over all instances: job, finished_s, coefficients."""
        found = self._each_store(lambda i: api.unit_key(i, unit, "latest"))
        if not found:
            raise ServiceError(f"no memscal service answered for unit {unit!r}", "no_service")
        return max(found, key=lambda d: d["finished_s"])

    def history(self, unit: str, limit: int = 100) -> list[dict]:
        """All results of a unit, newest first."""
        found = self._each_store(lambda i: api.unit_key(i, unit, "history"), {"limit": limit})
        rows = _once([r for d in found for r in d["results"]], lambda r: r["job"])
        return sorted(rows, key=lambda r: r["finished_s"], reverse=True)[:limit]
