"""Jobs, results and uploaded files of one service instance in SQLite (WAL journal,
synchronous=FULL: a row committed is on disk before the service acknowledges it).

A unit's ``latest`` result is its newest one whose verdict (report.quality) is not ``fail``,
or one an operator promoted (``promote``): a failed fit is kept in the history but never
replaces what the onboard computers fetch.

Job states: ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``. A job found
``running`` when the service starts was interrupted by a crash: it is queued again (up to
``max_attempts`` runs). A result row and the job's ``done`` state are written in one
transaction. Times are UNIX seconds (UTC).

Public names: JobStore, QuotaError, STATES, ACTIVE.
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
"""

#: Columns added after the first schema: (table, column, declaration); added on open.
_ADDED_COLUMNS = (("results", "verdict", "TEXT"),
                  ("results", "promoted", "INTEGER NOT NULL DEFAULT 0"),
                  ("jobs", "owner", "TEXT NOT NULL DEFAULT ''"),
                  ("results", "quality", "TEXT"))

#: Results that may be a unit's latest (see the module docstring).
_LATEST_OK = "(r.verdict IS NULL OR r.verdict != 'fail' OR r.promoted = 1)"

_JOB_COLS = ("id", "kind", "unit", "log_sha256", "options", "state", "phase", "fraction",
             "partial", "error", "attempts", "created_s", "started_s", "finished_s", "owner")


class QuotaError(Exception):
    """A submitter's share of the queue is used up (the message says how)."""


class JobStore:
    """The SQLite database ``<data>/memscal.sqlite``: one connection for writes and one for
    reads, each serialized by its own lock. In WAL mode a read does not wait for a write's
    commit (an fsync: milliseconds to tens of them on a busy disk), so status and fetch
    queries are not held up by the progress updates of running jobs."""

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

    # ------------------------------------------------------------------ files
    def add_file(self, sha: str, kind: str, name: str, size: int, path: str,
                 details: dict) -> None:
        self._tx("INSERT OR IGNORE INTO files VALUES (?,?,?,?,?,?,?)",
                 (sha, kind, name, size, path, time.time(), json.dumps(details)))

    def file(self, sha: str) -> dict | None:
        rows = self._query("SELECT * FROM files WHERE sha256=?", (sha,))
        if not rows:
            return None
        d = dict(rows[0])
        d["details"] = json.loads(d["details"])
        return d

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

    @staticmethod
    def _job_dict(row: sqlite3.Row) -> dict[str, Any]:
        d = {k: row[k] for k in _JOB_COLS}
        d["options"] = json.loads(d["options"])
        d["partial"] = json.loads(d["partial"]) if d["partial"] else None
        return d

    def job(self, job_id: str) -> dict | None:
        rows = self._query("SELECT * FROM jobs WHERE id=?", (job_id,))
        return self._job_dict(rows[0]) if rows else None

    def next_queued(self) -> dict | None:
        rows = self._query("SELECT * FROM jobs WHERE state='queued' ORDER BY seq LIMIT 1")
        return self._job_dict(rows[0]) if rows else None

    def count(self, state: str) -> int:
        return self._query("SELECT COUNT(*) FROM jobs WHERE state=?", (state,))[0][0]

    def mark_running(self, job_id: str) -> None:
        self._tx("UPDATE jobs SET state='running', attempts=attempts+1, started_s=?, "
                 "phase='starting', fraction=0, error=NULL WHERE id=?", (time.time(), job_id))

    def set_progress(self, job_id: str, phase: str, fraction: float,
                     partial: dict | None) -> None:
        if partial is None:
            self._tx("UPDATE jobs SET phase=?, fraction=? WHERE id=? AND state='running'",
                     (phase, fraction, job_id))
        else:
            self._tx("UPDATE jobs SET phase=?, fraction=?, partial=? WHERE id=? AND "
                     "state='running'", (phase, fraction, json.dumps(partial), job_id))

    def finish_job(self, job_id: str, unit: str, coefficients: str,
                   compare: str | None, quality: dict | None = None) -> bool:
        """State done and the result row in one transaction, only if the job is still
        running (a cancel that came first wins); returns whether it was stored."""
        now = time.time()
        with self._transaction() as db:
            cur = db.execute("UPDATE jobs SET state='done', phase='done', fraction=1, "
                             "finished_s=? WHERE id=? AND state='running'", (now, job_id))
            if cur.rowcount == 0:
                return False
            verdict = (quality or {}).get("verdict")
            db.execute("INSERT OR REPLACE INTO results (job_id, unit, finished_s, "
                       "coefficients, compare, verdict, quality) VALUES (?,?,?,?,?,?,?)",
                       (job_id, unit, now, coefficients, compare,
                        verdict if isinstance(verdict, str) else None,
                        json.dumps(quality) if quality else None))
        return True

    def end_job(self, job_id: str, state: str, error: str | None = None) -> bool:
        """Set a final state (failed, cancelled) of a job still queued or running."""
        cur = self._tx("UPDATE jobs SET state=?, error=?, finished_s=? WHERE id=? AND state "
                       "IN (?,?)", (state, error, time.time(), job_id, *ACTIVE))
        return cur.rowcount > 0

    def requeue(self, job_id: str) -> None:
        """A running job stopped by a clean service shutdown: queued again, the run not
        counted as an attempt."""
        self._tx("UPDATE jobs SET state='queued', phase='queued after shutdown', "
                 "attempts=MAX(attempts-1, 0) WHERE id=? AND state='running'", (job_id,))

    def retry_or_fail(self, job_id: str, max_attempts: int, why: str) -> bool:
        """A running job whose worker died without a report (killed, out of memory): queued
        again while it has had fewer than max_attempts runs, else failed with ``why``.
        Returns whether it was queued again."""
        with self._transaction() as db:
            cur = db.execute("UPDATE jobs SET state='queued', phase=? WHERE id=? AND "
                             "state='running' AND attempts < ?",
                             (f"queued again: {why}", job_id, max_attempts))
            if cur.rowcount:
                return True
            db.execute("UPDATE jobs SET state='failed', error=?, finished_s=? WHERE id=? AND "
                       "state='running'", (f"{why} ({max_attempts} attempts)", time.time(),
                                           job_id))
        return False

    def requeue_interrupted(self, max_attempts: int) -> tuple[list[str], list[str]]:
        """Jobs left ``running`` by a crash: queued again, or failed after max_attempts runs.
        Returns (requeued ids, failed ids)."""
        rows = self._query("SELECT id, attempts FROM jobs WHERE state='running'")
        again = [r["id"] for r in rows if r["attempts"] < max_attempts]
        failed = [r["id"] for r in rows if r["attempts"] >= max_attempts]
        for job_id in again:
            self._tx("UPDATE jobs SET state='queued', phase='requeued after restart' "
                     "WHERE id=?", (job_id,))
        for job_id in failed:
            self.end_job(job_id, "failed", f"interrupted {max_attempts} times (service "
                                           f"stopped while it ran)")
        return again, failed

    def list_jobs(self, state: str | None = None, unit: str | None = None,
                  limit: int = 100) -> list[dict]:
        where, args = [], []
        if state:
            where.append("state=?")
            args.append(state)
        if unit:
            where.append("unit=?")
            args.append(unit)
        sql = ("SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY seq DESC LIMIT ?")
        return [self._job_dict(r) for r in self._query(sql, (*args, limit))]

    # ------------------------------------------------------------------ results
    def result(self, job_id: str) -> dict | None:
        rows = self._query("SELECT * FROM results WHERE job_id=?", (job_id,))
        return dict(rows[0]) if rows else None

    def unit_results(self, unit: str, limit: int | None = None,
                     latest_only: bool = False) -> list[dict]:
        """Results of a unit, newest first (coefficients text included); ``latest_only``:
        only those that may be its latest (not a failed fit, unless promoted)."""
        rows = self._query("SELECT r.*, j.kind, j.log_sha256 FROM results r JOIN jobs j ON "
                           "j.id = r.job_id WHERE r.unit=?"
                           + (f" AND {_LATEST_OK}" if latest_only else "")
                           + " ORDER BY r.finished_s DESC LIMIT ?",
                           (unit, -1 if limit is None else limit))
        return [dict(r) for r in rows]

    def set_quality(self, job_id: str, quality: dict) -> None:
        """Store the verdict summary of a result written before it was kept (best effort:
        a store that refuses writes just means it is parsed again next time)."""
        try:
            self._tx("UPDATE results SET quality=?, verdict=COALESCE(verdict, ?) WHERE "
                     "job_id=?", (json.dumps(quality), quality.get("verdict"), job_id))
        except sqlite3.Error:
            pass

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
                                 f"{_LATEST_OK} ORDER BY finished_s DESC LIMIT 1",
                                 (d["unit"],))
            d["latest_job"] = latest[0]["job_id"] if latest else None
            d["latest_finished_s"] = latest[0]["finished_s"] if latest else None
            out.append(d)
        return out
