"""Jobs, results and uploaded files of one service instance in SQLite (WAL journal,
synchronous=FULL: a row committed is on disk before the service acknowledges it).

A unit's ``latest`` result is its newest one whose verdict (report.quality) is not ``fail``,
or one an operator promoted (``promote``): a failed fit is kept in the history but never
replaces what the onboard computers fetch. A weak result (quality.determined.weak: it
determines less than a quarter of its coefficients) is the latest only while the unit has
no result that is not weak.

Job states: ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``. A job found
``running`` when the service starts was interrupted by a crash: it is queued again (up to
``max_attempts`` runs). A result row and the job's ``done`` state are written in one
transaction. Times are UNIX seconds (UTC).

Leases: ``claim_next`` takes the oldest queued job for an instance until ``lease_expires_s``;
the instance renews it while the job runs (``renew_lease``), and ``requeue_expired`` queues
again (or fails) the jobs of an instance that stopped renewing. ``finish_job``,
``set_progress``, ``end_job``, ``retry_or_fail`` and ``requeue`` given ``instance`` act only
on a job leased by it: an instance whose lease was taken over cannot publish a result.

Upload sessions (``upload_*``): the offset and parts of an upload in progress, advanced by
compare-and-set so that two writers of one upload cannot both append at one offset.

The same API over PostgreSQL, shared by several instances: memscal.service.pgstore.

Public names: JobStore, QuotaError, StoreError, STATES, ACTIVE.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from memscal.errors import MemscalError

STATES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE = ("queued", "running")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS files (
    sha256 TEXT PRIMARY KEY, kind TEXT NOT NULL, name TEXT NOT NULL, size INTEGER NOT NULL,
    path TEXT NOT NULL, created_s REAL NOT NULL, details TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT UNIQUE NOT NULL, kind TEXT NOT NULL,
    unit TEXT NOT NULL, log_sha256 TEXT NOT NULL, options TEXT NOT NULL, state TEXT NOT NULL,
    phase TEXT NOT NULL DEFAULT '', fraction REAL NOT NULL DEFAULT 0, partial TEXT,
    error TEXT, attempts INTEGER NOT NULL DEFAULT 0, created_s REAL NOT NULL,
    started_s REAL, finished_s REAL);
CREATE INDEX IF NOT EXISTS jobs_unit ON jobs (unit, seq);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS results (
    job_id TEXT PRIMARY KEY REFERENCES jobs(id), unit TEXT NOT NULL, finished_s REAL NOT NULL,
    coefficients TEXT NOT NULL, compare TEXT);
CREATE INDEX IF NOT EXISTS results_unit ON results (unit, finished_s);
CREATE TABLE IF NOT EXISTS uploads (
    sha256 TEXT PRIMARY KEY, size INTEGER NOT NULL, kind TEXT NOT NULL, suffix TEXT NOT NULL,
    name TEXT NOT NULL, owner TEXT NOT NULL, upload_offset INTEGER NOT NULL DEFAULT 0,
    parts TEXT NOT NULL DEFAULT '[]', created_s REAL NOT NULL, updated_s REAL NOT NULL);
CREATE INDEX IF NOT EXISTS uploads_owner ON uploads (owner);
"""

#: Columns added after the first schema: (table, column, declaration); added on open.
_ADDED_COLUMNS = (("results", "verdict", "TEXT"),
                  ("results", "promoted", "INTEGER NOT NULL DEFAULT 0"),
                  ("jobs", "owner", "TEXT NOT NULL DEFAULT ''"),
                  ("results", "quality", "TEXT"),
                  ("jobs", "lease_owner", "TEXT"),
                  ("jobs", "lease_expires_s", "REAL"),
                  ("results", "weak", "INTEGER NOT NULL DEFAULT 0"))

#: Results that may be a unit's latest (see the module docstring).
_LATEST_OK = "(r.verdict IS NULL OR r.verdict != 'fail' OR r.promoted = 1)"
#: Their order, the latest first: results that are not weak (or promoted), newest first.
_LATEST_ORDER = "(r.weak = 0 OR r.promoted = 1) DESC, r.finished_s DESC"


def _result_columns(quality: dict | None) -> tuple[str | None, str | None, int]:
    """(verdict, quality JSON, weak) of a result's columns from its quality summary; weak 1
    where it determines too little (quality.determined)."""
    q = quality or {}
    verdict, det = q.get("verdict"), q.get("determined")
    return (verdict if isinstance(verdict, str) else None,
            json.dumps(quality) if quality else None,
            int(bool(isinstance(det, dict) and det.get("weak"))))

_JOB_COLS = ("id", "kind", "unit", "log_sha256", "options", "state", "phase", "fraction",
             "partial", "error", "attempts", "created_s", "started_s", "finished_s", "owner",
             "lease_owner", "lease_expires_s")

_UPLOAD_KEYS = ("sha256", "size", "kind", "suffix", "name", "owner", "offset", "parts",
                "created_s", "updated_s")


class QuotaError(Exception):
    """A submitter's share of the queue is used up (the message says how)."""


class StoreError(MemscalError):
    """A job store that cannot be opened or used as configured: an unknown store URL, an
    unreachable database server, a database schema newer than this memscal knows."""


def lease_expired_phase(owner: str | None) -> str:
    """The phase of a job queued again because the lease of ``owner`` expired."""
    return f"queued again: lease of {owner} expired"


def lease_expired_error(owner: str | None, max_attempts: int) -> str:
    """The error of a job failed because its lease expired ``max_attempts`` times."""
    return (f"lease of {owner} expired ({max_attempts} attempts): the instances that ran it "
            "stopped, or lost the job store, while it ran")


def _upload_dict(row) -> dict[str, Any]:
    d = {k: row[k] for k in ("sha256", "size", "kind", "suffix", "name", "owner", "created_s",
                             "updated_s")}
    d["offset"] = row["upload_offset"]
    parts = row["parts"]
    d["parts"] = json.loads(parts) if isinstance(parts, str) else list(parts)
    return {k: d[k] for k in _UPLOAD_KEYS}


class StoreReads:
    """The statements that both job stores (JobStore, memscal.service.pgstore.PgJobStore)
    write in the same SQL, reads mostly: ``_P`` is the driver's placeholder, ``_NO_LIMIT``
    its "LIMIT all", ``_ERRORS`` its errors; ``_query`` returns rows that index by column
    name."""

    _P = "?"
    _NO_LIMIT: int | None = -1
    _ERRORS: tuple[type[Exception], ...] = (sqlite3.Error,)

    #: the larger of two values, and the clause that locks selected rows for this
    #: transaction while other instances' claims skip them
    _GREATEST = "MAX"
    _SKIP_LOCKED = ""

    def _now(self, now: float | None = None) -> tuple[str, tuple]:
        """The SQL of the present (UNIX s), or of ``now`` if given, and its arguments: here
        the host's clock; PostgreSQL's store uses the database's."""
        return self._P, (time.time() if now is None else float(now),)

    def _leased(self, instance: str | None) -> tuple[str, tuple]:
        """The condition (and its argument) that a job is leased by ``instance``, if given."""
        return ("", ()) if instance is None else (f" AND lease_owner={self._P}", (instance,))

    def requeue_expired(self, max_attempts: int,
                        now: float | None = None) -> tuple[list[str], list[str]]:
        """Running jobs whose lease expired before ``now`` (UNIX seconds; default: the
        store's present): queued again while they have had fewer than ``max_attempts``
        runs, else failed. Returns (requeued ids, failed ids); safe to call from several
        instances (each takes other jobs)."""
        p, (now_sql, now_args) = self._P, self._now(now)
        again, failed = [], []
        with self._transaction() as db:
            rows = db.execute(f"SELECT id, attempts, lease_owner FROM jobs WHERE "
                              f"state='running' AND lease_expires_s < {now_sql} ORDER BY seq"
                              + self._SKIP_LOCKED, now_args).fetchall()
            for r in rows:
                if r["attempts"] < max_attempts:
                    db.execute(f"UPDATE jobs SET state='queued', phase={p}, lease_owner=NULL, "
                               f"lease_expires_s=NULL WHERE id={p}",
                               (lease_expired_phase(r["lease_owner"]), r["id"]))
                    again.append(r["id"])
                else:
                    db.execute(f"UPDATE jobs SET state='failed', error={p}, finished_s="
                               f"{now_sql}, lease_expires_s=NULL WHERE id={p}",
                               (lease_expired_error(r["lease_owner"], max_attempts),
                                *now_args, r["id"]))
                    failed.append(r["id"])
        return again, failed

    def finish_job(self, job_id: str, unit: str, coefficients: str,
                   compare: str | None, quality: dict | None = None,
                   instance: str | None = None) -> bool:
        """State done and the result row in one transaction, only if the job is still
        running (a cancel that came first wins) and, if ``instance`` is given, leased by
        it; returns whether it was stored. A result stored again replaces the old one and
        its promotion."""
        cond, arg = self._leased(instance)
        p, (now_sql, now_args) = self._P, self._now()
        with self._transaction() as db:
            cur = db.execute(f"UPDATE jobs SET state='done', phase='done', fraction=1, "
                             f"finished_s={now_sql}, lease_expires_s=NULL WHERE id={p} AND "
                             f"state='running'" + cond, (*now_args, job_id, *arg))
            if cur.rowcount == 0:
                return False
            db.execute(f"INSERT INTO results (job_id, unit, finished_s, coefficients, compare, "
                       f"verdict, quality, weak) VALUES ({p},{p},{now_sql},{p},{p},{p},{p},{p}) "
                       f"ON CONFLICT (job_id) DO UPDATE SET unit=EXCLUDED.unit, finished_s="
                       f"EXCLUDED.finished_s, coefficients=EXCLUDED.coefficients, compare="
                       f"EXCLUDED.compare, verdict=EXCLUDED.verdict, promoted=0, quality="
                       f"EXCLUDED.quality, weak=EXCLUDED.weak",
                       (job_id, unit, *now_args, coefficients, compare,
                        *_result_columns(quality)))
        return True

    def end_job(self, job_id: str, state: str, error: str | None = None,
                instance: str | None = None) -> bool:
        """Set a final state (failed, cancelled) of a job still queued or running (and, if
        ``instance`` is given, leased by it)."""
        cond, arg = self._leased(instance)
        p, (now_sql, now_args) = self._P, self._now()
        return self._changed(f"UPDATE jobs SET state={p}, error={p}, finished_s={now_sql}, "
                             f"lease_expires_s=NULL WHERE id={p} AND state IN ({p},{p})" + cond,
                             (state, error, *now_args, job_id, *ACTIVE, *arg)) > 0

    def requeue(self, job_id: str, instance: str | None = None) -> bool:
        """A running job stopped by a clean service shutdown: queued again, the run not
        counted as an attempt (only if leased by ``instance``, if given). Returns whether
        it was queued again."""
        cond, arg = self._leased(instance)
        return self._changed(f"UPDATE jobs SET state='queued', phase='queued after shutdown', "
                             f"attempts={self._GREATEST}(attempts-1, 0), lease_owner=NULL, "
                             f"lease_expires_s=NULL WHERE id={self._P} AND state='running'"
                             + cond, (job_id, *arg)) > 0

    def retry_or_fail(self, job_id: str, max_attempts: int, why: str,
                      instance: str | None = None) -> bool:
        """A running job whose worker died without a report (killed, out of memory): queued
        again while it has had fewer than max_attempts runs, else failed with ``why``
        (only a job leased by ``instance``, if given). Returns whether it was queued
        again."""
        cond, arg = self._leased(instance)
        p, (now_sql, now_args) = self._P, self._now()
        with self._transaction() as db:
            cur = db.execute(f"UPDATE jobs SET state='queued', phase={p}, lease_owner=NULL, "
                             f"lease_expires_s=NULL WHERE id={p} AND state='running' AND "
                             f"attempts < {p}" + cond,
                             (f"queued again: {why}", job_id, max_attempts, *arg))
            if cur.rowcount:
                return True
            db.execute(f"UPDATE jobs SET state='failed', error={p}, finished_s={now_sql}, "
                       f"lease_expires_s=NULL WHERE id={p} AND state='running'" + cond,
                       (f"{why} ({max_attempts} attempts)", *now_args, job_id, *arg))
        return False

    def set_progress(self, job_id: str, phase: str, fraction: float,
                     partial: dict | None, instance: str | None = None) -> bool:
        """Record a running job's progress (``partial``: the latest estimate; None keeps
        the one before), of ``instance``'s lease if given; returns whether it was
        recorded."""
        cond, arg = self._leased(instance)
        p = self._P
        return self._changed(f"UPDATE jobs SET phase={p}, fraction={p}, partial=COALESCE({p}, "
                             f"partial) WHERE id={p} AND state='running'" + cond,
                             (phase, fraction, None if partial is None else json.dumps(partial),
                              job_id, *arg)) > 0

    def set_quality(self, job_id: str, quality: dict) -> None:
        """Store the verdict summary of a result written before it was kept (best effort:
        a store that refuses writes just means it is parsed again next time)."""
        try:
            self._tx(f"UPDATE results SET quality={self._P}, verdict=COALESCE(verdict, "
                     f"{self._P}) WHERE job_id={self._P}",
                     (json.dumps(quality), quality.get("verdict"), job_id))
        except self._ERRORS:
            pass

    @staticmethod
    def _job_dict(row) -> dict[str, Any]:
        d = {k: row[k] for k in _JOB_COLS}
        d["options"] = json.loads(d["options"])
        d["partial"] = json.loads(d["partial"]) if d["partial"] else None
        return d

    def job(self, job_id: str) -> dict | None:
        rows = self._query(f"SELECT * FROM jobs WHERE id={self._P}", (job_id,))
        return self._job_dict(rows[0]) if rows else None

    def count(self, state: str) -> int:
        return self._query(f"SELECT COUNT(*) AS n FROM jobs WHERE state={self._P}",
                           (state,))[0]["n"]

    def list_jobs(self, state: str | None = None, unit: str | None = None,
                  limit: int = 100) -> list[dict]:
        where, args = [], []
        if state:
            where.append(f"state={self._P}")
            args.append(state)
        if unit:
            where.append(f"unit={self._P}")
            args.append(unit)
        sql = ("SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "")
               + f" ORDER BY seq DESC LIMIT {self._P}")
        return [self._job_dict(r) for r in self._query(sql, (*args, limit))]

    def result(self, job_id: str) -> dict | None:
        rows = self._query(f"SELECT * FROM results WHERE job_id={self._P}", (job_id,))
        return dict(rows[0]) if rows else None

    def result_quality(self, job_id: str) -> str | None:
        """The stored quality summary (JSON text) of a job's result, or None: a status
        needs only this, not the result's documents."""
        rows = self._query(f"SELECT quality FROM results WHERE job_id={self._P}", (job_id,))
        return rows[0]["quality"] if rows else None

    def unit_results(self, unit: str, limit: int | None = None,
                     latest_only: bool = False) -> list[dict]:
        """Results of a unit, newest first (coefficients text included); ``latest_only``:
        only those that may be its latest (not a failed fit, unless promoted), the latest
        first (_LATEST_ORDER)."""
        rows = self._query(f"SELECT r.*, j.kind, j.log_sha256 FROM results r JOIN jobs j ON "
                           f"j.id = r.job_id WHERE r.unit={self._P}"
                           + (f" AND {_LATEST_OK} ORDER BY {_LATEST_ORDER}" if latest_only
                              else " ORDER BY r.finished_s DESC") + f" LIMIT {self._P}",
                           (unit, self._NO_LIMIT if limit is None else limit))
        return [dict(r) for r in rows]

    def file(self, sha: str) -> dict | None:
        rows = self._query(f"SELECT * FROM files WHERE sha256={self._P}", (sha,))
        if not rows:
            return None
        d = dict(rows[0])
        d["details"] = json.loads(d["details"])
        return d

    def upload_get(self, sha: str) -> dict | None:
        rows = self._query(f"SELECT * FROM uploads WHERE sha256={self._P}", (sha,))
        return _upload_dict(rows[0]) if rows else None

    def upload_delete(self, sha: str) -> None:
        self._tx(f"DELETE FROM uploads WHERE sha256={self._P}", (sha,))


class JobStore(StoreReads):
    """The SQLite database ``<data>/memscal.sqlite``: one connection for writes and one for
    reads, each serialized by its own lock. In WAL mode a read does not wait for a write's
    commit (an fsync: milliseconds to tens of them on a busy disk), so status and fetch
    queries are not held up by the progress updates of running jobs. Several store objects
    (processes) may open one file: claims and compare-and-set writes are transactions."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            for table, column, decl in _ADDED_COLUMNS:
                have = {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}
                if column not in have:
                    self._db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")
        self._rdb = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._rdb.row_factory = sqlite3.Row
        self._rlock = threading.Lock()

    def close(self) -> None:
        with self._rlock:
            self._rdb.close()
        with self._lock:
            self._db.close()

    @contextmanager
    def _transaction(self):
        """BEGIN IMMEDIATE .. COMMIT under the lock; rolled back on any error (a failed
        COMMIT, a full disk for one, has already ended the transaction: no second error)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise

    def _changed(self, sql: str, args: tuple = ()) -> int:
        """One write; the number of rows it changed."""
        return self._tx(sql, args).rowcount

    def _tx(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        with self._lock:
            return self._db.execute(sql, args)

    def _query(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        with self._rlock:
            return self._rdb.execute(sql, args).fetchall()

    def version(self) -> int:
        """A number that changes whenever any connection (this store's writer, another
        process) has committed since the last call that returned it (SQLite data_version on
        the read connection): answers computed at one version hold until it changes."""
        with self._rlock:
            return self._rdb.execute("PRAGMA data_version").fetchone()[0]

    # ------------------------------------------------------------------ instance
    def instance_id(self, wanted: str | None = None) -> str:
        """This data folder's instance id: ``wanted`` if given, else the stored one, else a
        new ``memscal-<8 hex>``; stored so that restarts keep their keys."""
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key='instance'").fetchone()
            value = wanted or (row["value"] if row else f"memscal-{uuid.uuid4().hex[:8]}")
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('instance', ?)", (value,))
            return value

    def store_id(self) -> str:
        """This store's own id (``sqlite-<32 hex>``, made once): instances answering from
        the same store give the same id (memscal.service.client asks one of them)."""
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key='store'").fetchone()
            if row is not None:
                return row["value"]
            value = f"sqlite-{uuid.uuid4().hex}"
            self._db.execute("INSERT INTO meta VALUES ('store', ?)", (value,))
            return value

    # ------------------------------------------------------------------ files
    def add_file(self, sha: str, kind: str, name: str, size: int, path: str,
                 details: dict) -> None:
        self._tx("INSERT OR IGNORE INTO files VALUES (?,?,?,?,?,?,?)",
                 (sha, kind, name, size, path, time.time(), json.dumps(details)))

    # ------------------------------------------------------------------ uploads
    def upload_begin(self, sha: str, meta: dict) -> dict:
        """The session of upload ``sha``, created (offset 0, no parts) from ``meta`` (size,
        kind, suffix, name, owner) if absent; an existing one is returned unchanged."""
        now = time.time()
        with self._transaction() as db:
            db.execute("INSERT OR IGNORE INTO uploads (sha256, size, kind, suffix, name, owner, "
                       "created_s, updated_s) VALUES (?,?,?,?,?,?,?,?)",
                       (sha, int(meta["size"]), meta["kind"], meta.get("suffix", ""),
                        meta.get("name", ""), meta.get("owner", ""), now, now))
            row = db.execute("SELECT * FROM uploads WHERE sha256=?", (sha,)).fetchone()
        return _upload_dict(row)

    def upload_advance(self, sha: str, expected_offset: int, new_offset: int,
                       part: dict) -> bool:
        """Compare-and-set: only if the stored offset is ``expected_offset``, set it to
        ``new_offset`` and append ``part`` to the parts. Returns whether it happened."""
        cur = self._tx("UPDATE uploads SET upload_offset=?, parts=json_insert(parts, '$[#]', "
                       "json(?)), updated_s=? WHERE sha256=? AND upload_offset=?",
                       (new_offset, json.dumps(part), time.time(), sha, expected_offset))
        return cur.rowcount > 0

    def upload_bytes_of(self, owner: str) -> int:
        """The announced sizes of ``owner``'s upload sessions, summed (bytes)."""
        return self._query("SELECT COALESCE(SUM(size), 0) FROM uploads WHERE owner=?",
                           (owner,))[0][0]

    def uploads_idle(self, max_age_s: float, now: float | None = None) -> list[str]:
        """The shas of sessions not updated for more than ``max_age_s`` seconds before
        ``now`` (UNIX seconds; default: the present)."""
        now = time.time() if now is None else now
        rows = self._query("SELECT sha256 FROM uploads WHERE updated_s < ? ORDER BY "
                           "updated_s", (now - max_age_s,))
        return [r[0] for r in rows]

    # ------------------------------------------------------------------ jobs
    def create_job(self, kind: str, unit: str, log_sha: str, options: dict,
                   max_active: int, owner: str = "",
                   max_per_owner: int | None = None) -> dict | None:
        """Persist a queued job; None if ``max_active`` jobs are already queued or running;
        QuotaError if ``owner`` has ``max_per_owner`` of them."""
        job_id = uuid.uuid4().hex[:16]
        with self._transaction() as db:
            (n,) = db.execute("SELECT COUNT(*) FROM jobs WHERE state IN (?,?)",
                              ACTIVE).fetchone()
            if n >= max_active:
                return None
            if max_per_owner is not None:
                (mine,) = db.execute("SELECT COUNT(*) FROM jobs WHERE state IN (?,?) AND "
                                     "owner=?", (*ACTIVE, owner)).fetchone()
                if mine >= max_per_owner:
                    raise QuotaError(f"{mine} jobs of {owner!r} are queued or running: its "
                                     f"share of the queue is {max_per_owner}")
            db.execute("INSERT INTO jobs (id, kind, unit, log_sha256, options, state, "
                       "created_s, owner) VALUES (?,?,?,?,?,'queued',?,?)",
                       (job_id, kind, unit, log_sha, json.dumps(options), time.time(), owner))
        return self.job(job_id)

    def mark_running(self, job_id: str) -> None:
        """Run a job without a lease (one instance per store: see ``claim_next``)."""
        self._tx("UPDATE jobs SET state='running', attempts=attempts+1, started_s=?, "
                 "phase='starting', fraction=0, error=NULL, lease_owner=NULL, "
                 "lease_expires_s=NULL WHERE id=?", (time.time(), job_id))

    # ------------------------------------------------------------------ leases
    def claim_next(self, instance: str, lease_s: float) -> dict | None:
        """Take the oldest queued job: running (attempts + 1), leased by ``instance`` for
        ``lease_s`` seconds from now. None if nothing is queued. Atomic across the store
        objects and processes of one file (BEGIN IMMEDIATE)."""
        now = time.time()
        with self._transaction() as db:
            row = db.execute("SELECT seq FROM jobs WHERE state='queued' ORDER BY seq "
                             "LIMIT 1").fetchone()
            if row is None:
                return None
            db.execute("UPDATE jobs SET state='running', attempts=attempts+1, started_s=?, "
                       "phase='starting', fraction=0, error=NULL, lease_owner=?, "
                       "lease_expires_s=? WHERE seq=?", (now, instance, now + lease_s,
                                                         row["seq"]))
            job = db.execute("SELECT * FROM jobs WHERE seq=?", (row["seq"],)).fetchone()
        return self._job_dict(job)

    def renew_lease(self, job_id: str, instance: str, lease_s: float) -> bool:
        """Extend the lease of a running job of ``instance`` to ``lease_s`` seconds from
        now. False if the job is no longer running or leased by it: its worker must stop
        (another instance took it over, or it was cancelled)."""
        cur = self._tx("UPDATE jobs SET lease_expires_s=? WHERE id=? AND state='running' AND "
                       "lease_owner=?", (time.time() + lease_s, job_id, instance))
        return cur.rowcount > 0

    # ------------------------------------------------------------------ running jobs
    def requeue_interrupted(self, max_attempts: int,
                            instance: str | None = None) -> tuple[list[str], list[str]]:
        """Jobs left ``running`` by a crash: queued again, or failed after max_attempts runs.
        With ``instance``: only its own and unleased ones (a shared store's other instances
        are alive; their jobs expire by ``requeue_expired``). Returns (requeued ids, failed
        ids)."""
        cond, arg = ("", ()) if instance is None else (
            " AND (lease_owner=? OR lease_owner IS NULL)", (instance,))
        now = time.time()
        with self._transaction() as db:
            rows = db.execute("SELECT id, attempts FROM jobs WHERE state='running'" + cond
                              + " ORDER BY seq", arg).fetchall()
            again = [r["id"] for r in rows if r["attempts"] < max_attempts]
            failed = [r["id"] for r in rows if r["attempts"] >= max_attempts]
            for job_id in again:
                db.execute("UPDATE jobs SET state='queued', phase='requeued after restart', "
                           "lease_owner=NULL, lease_expires_s=NULL WHERE id=?", (job_id,))
            for job_id in failed:
                db.execute("UPDATE jobs SET state='failed', error=?, finished_s=?, "
                           "lease_expires_s=NULL WHERE id=?",
                           (f"interrupted {max_attempts} times (service stopped while it "
                            f"ran)", now, job_id))
        return again, failed

    # ------------------------------------------------------------------ results
    def promote(self, job_id: str) -> dict:
        """An operator's choice: a result (even a failed fit) may be its unit's latest, and
        is the newest from now on. Returns the result row; KeyError if there is none."""
        with self._transaction() as db:
            cur = db.execute("UPDATE results SET promoted=1, finished_s=? WHERE job_id=?",
                             (time.time(), job_id))
            if cur.rowcount == 0:
                raise KeyError(job_id)
        return self.result(job_id)

    def units(self) -> list[dict]:
        rows = self._query(
            "SELECT unit, COUNT(*) AS jobs, SUM(state='done') AS done, MAX(created_s) AS "
            "last_submitted_s FROM jobs GROUP BY unit ORDER BY unit")
        out = []
        for r in rows:
            d = dict(r)
            latest = self._query(f"SELECT job_id, finished_s FROM results r WHERE unit=? AND "
                                 f"{_LATEST_OK} ORDER BY {_LATEST_ORDER} LIMIT 1",
                                 (d["unit"],))
            d["latest_job"] = latest[0]["job_id"] if latest else None
            d["latest_finished_s"] = latest[0]["finished_s"] if latest else None
            out.append(d)
        return out
