"""The job store of several service instances sharing one PostgreSQL database: the API and
semantics of memscal.service.jobstore.JobStore (read that module's docstring), with
``FOR UPDATE SKIP LOCKED`` claims and compare-and-set writes that hold across instances.

One connection for writes and one for reads (autocommit; a transaction where a method needs
one), each serialized by a lock; a connection found broken is opened again on the next
call. Times written by this store come from the database server's clock (UNIX seconds), so
the instances' leases are measured by one clock.

Schema: the versioned files ``migrations/pg_NNNN_*.sql``, applied at open in one
transaction under an advisory lock (instances starting at once apply them once); a
database whose schema is newer than this memscal knows is refused (StoreError).

Instance ids: a shared database has no single stored id. ``instance_id`` registers the
id it is given (or a new ``memscal-<8 hex>``) in the ``instances`` table; the id of an
instance is kept in its own scratch folder (memscal.service.stores.instance_id).

Public names: PgJobStore, migrate, SCHEMA_VERSION, describe.
"""

from __future__ import annotations

import json
import re
import threading
import uuid
from contextlib import contextmanager
from importlib import resources

import psycopg
from psycopg.conninfo import conninfo_to_dict
from psycopg.rows import dict_row
from psycopg.types.json import Jsonb

from memscal import __version__
from memscal.service.jobstore import (
    _LATEST_OK,
    _LATEST_ORDER,
    ACTIVE,
    QuotaError,
    StoreError,
    StoreReads,
    _upload_dict,
)

#: The database clock, UNIX seconds (the start of the current transaction).
_NOW = "date_part('epoch', now())"

#: Advisory lock keys ("memscal" and a number): schema changes, job creation (the queue
#: limit and the owners' quotas are checked and used in one step).
_LOCK_SCHEMA = 0x6D656D7363616C01
_LOCK_QUEUE = 0x6D656D7363616C02

_CONNECT_TIMEOUT_S = 10


def _migrations() -> list[tuple[int, str, str]]:
    """(version, file name, SQL) of the package's migration files, by version."""
    found = []
    for entry in resources.files("memscal.service").joinpath("migrations").iterdir():
        m = re.fullmatch(r"pg_(\d{4})_\w+\.sql", entry.name)
        if m:
            found.append((int(m[1]), entry.name, entry.read_text(encoding="utf-8")))
    found.sort()
    if not found:
        raise StoreError("memscal's PostgreSQL migrations (memscal/service/migrations/"
                         "pg_*.sql) are missing from its installation: reinstall memscal")
    if [v for v, _, _ in found] != list(range(1, len(found) + 1)):
        raise StoreError(f"memscal's PostgreSQL migrations are not numbered 1..N: "
                         f"{[name for _, name, _ in found]}")
    return found


_MIGRATIONS = _migrations()

#: The schema version this code writes and reads.
SCHEMA_VERSION = _MIGRATIONS[-1][0]


def describe(dsn: str) -> str:
    """Where ``dsn`` points, without its password: ``host H port P database D user U``."""
    try:
        p = conninfo_to_dict(dsn)
    except psycopg.Error:
        return "an unparsable PostgreSQL URL"
    return (f"host {p.get('host') or p.get('hostaddr') or 'localhost (default)'} port "
            f"{p.get('port') or '5432 (default)'} database {p.get('dbname') or '(default)'} "
            f"user {p.get('user') or '(default)'}")


def _scrub(text: str, dsn: str) -> str:
    """``text`` without the password of ``dsn``."""
    try:
        password = conninfo_to_dict(dsn).get("password")
    except psycopg.Error:
        m = re.search(r"://[^:/@]*:([^@/]*)@", dsn)
        password = m and m[1]
    return text.replace(password, "***") if password else text


def _connect(dsn: str, wrap: bool = True) -> psycopg.Connection:
    """An autocommit connection with dict rows. If the server is unreachable or refuses:
    StoreError (its message names where, never the password), or with ``wrap`` False the
    driver's OperationalError (a connection opened again while the store is in use fails
    like any other query)."""
    try:
        params = conninfo_to_dict(dsn)
    except psycopg.Error as exc:
        raise StoreError(f"invalid PostgreSQL URL: {_scrub(str(exc), dsn)}") from None
    extra = {} if "connect_timeout" in params else {"connect_timeout": _CONNECT_TIMEOUT_S}
    if "application_name" not in params:
        extra["application_name"] = "memscal"
    try:
        return psycopg.connect(dsn, autocommit=True, row_factory=dict_row, **extra)
    except psycopg.Error as exc:
        if not wrap:
            raise
        why = _scrub(str(exc).strip(), dsn)
        raise StoreError(f"cannot reach the PostgreSQL job store at {describe(dsn)}: "
                         f"{why}") from None


def _migrate(db: psycopg.Connection, target: int | None = None) -> int:
    """Bring ``db``'s schema to ``target`` (default: SCHEMA_VERSION) in one transaction
    under an advisory lock; returns the version it is at. StoreError if it is newer than
    SCHEMA_VERSION."""
    target = SCHEMA_VERSION if target is None else target
    with db.transaction():
        db.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_SCHEMA,))
        db.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, "
                   "name TEXT NOT NULL, applied_s DOUBLE PRECISION NOT NULL)")
        have = db.execute("SELECT COALESCE(MAX(version), 0) AS v FROM schema_version"
                          ).fetchone()["v"]
        if have > SCHEMA_VERSION:
            raise StoreError(f"the PostgreSQL job store ({describe(_dsn_of(db))}) is at "
                             f"schema version {have}, newer than memscal {__version__} knows "
                             f"(versions 1 to {SCHEMA_VERSION}): a newer memscal has used it; "
                             f"upgrade memscal on this host to use that database")
        for version, name, sql in _MIGRATIONS:
            if have < version <= target:
                db.execute(sql)
                db.execute(f"INSERT INTO schema_version VALUES (%s, %s, {_NOW})",
                           (version, name))
                have = version
    return have


def _dsn_of(db: psycopg.Connection) -> str:
    return db.info.dsn


def migrate(dsn: str, target: int | None = None) -> int:
    """Apply the migrations up to ``target`` (default: all) to the database of ``dsn``;
    returns its schema version. PgJobStore does this itself when it opens."""
    db = _connect(dsn)
    try:
        return _migrate(db, target)
    finally:
        db.close()


class PgJobStore(StoreReads):
    """A PostgreSQL job store (``dsn``: a libpq URL or conninfo string); the methods,
    arguments and returned dicts of JobStore."""

    _P = "%s"
    _GREATEST = "GREATEST"
    _SKIP_LOCKED = " FOR UPDATE SKIP LOCKED"
    _NO_LIMIT = None
    _ERRORS = (psycopg.Error,)

    def _now(self, now: float | None = None) -> tuple[str, tuple]:
        """The database's present (every instance judges leases by one clock), or ``now``."""
        return (_NOW, ()) if now is None else ("%s::float8", (float(now),))

    def __init__(self, dsn: str):
        self.dsn = dsn
        self.where = describe(dsn)
        self._lock = threading.Lock()
        self._rlock = threading.Lock()
        self._db = _connect(dsn)
        self._rdb = None
        self._listener = None
        self._closing = threading.Event()
        self._listening = threading.Event()
        self._vlock = threading.Lock()
        self._seen = 0
        self._own_write = True
        try:
            _migrate(self._db)
            self._rdb = _connect(dsn)
            self._listener = threading.Thread(target=self._listen, daemon=True,
                                              name="pg-changes")
            self._listener.start()
        except psycopg.Error as exc:
            self.close()
            raise StoreError(f"cannot prepare the PostgreSQL job store at {self.where}: "
                             f"{_scrub(str(exc), dsn)}") from None
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._closing.set()
        if self._listener is not None:
            self._listener.join(timeout=5)
        with self._rlock:
            if self._rdb is not None:
                self._rdb.close()
        with self._lock:
            self._db.close()

    # ------------------------------------------------------------------ connections
    def _writer(self) -> psycopg.Connection:
        """The write connection (lock held), opened again if it broke."""
        if self._db.closed or self._db.broken:
            self._db = _connect(self.dsn, wrap=False)
        return self._db

    @contextmanager
    def _transaction(self):
        """One transaction on the write connection under its lock; rolled back on error."""
        with self._lock:
            db = self._writer()
            try:
                with db.transaction():
                    yield db
            finally:
                self._own_write = True

    def _tx(self, sql: str, args: tuple | dict = ()) -> int:
        """One statement on the write connection; returns the number of rows it changed."""
        with self._lock:
            try:
                return self._writer().execute(sql, args).rowcount
            finally:
                self._own_write = True        # after the commit: see version()

    def _changed(self, sql: str, args: tuple | dict = ()) -> int:
        return self._tx(sql, args)

    def _tx_rows(self, sql: str, args: tuple | dict = ()) -> list[dict]:
        with self._lock:
            try:
                return self._writer().execute(sql, args).fetchall()
            finally:
                self._own_write = True

    def _query(self, sql: str, args: tuple | dict = ()) -> list[dict]:
        """One read on the read connection; tried again once on a connection that broke
        (a server restart)."""
        with self._rlock:
            for attempt in (1, 2):
                if self._rdb.closed or self._rdb.broken:
                    self._rdb = _connect(self.dsn, wrap=False)
                try:
                    return self._rdb.execute(sql, args).fetchall()
                except psycopg.OperationalError:
                    if attempt == 2 or not self._rdb.broken:
                        raise
            raise AssertionError("unreachable")

    def version(self) -> int:
        """A number that changes whenever any instance has committed a change of jobs,
        results or files (a counter bumped at commit by triggers): answers computed at one
        version hold until it changes. The counter is kept in memory from the commits'
        notifications (``_listen``), so a cached answer costs no query; it is read from the
        database after this store's own writes (visible at once to whoever wrote) and
        while the listener is not connected. Another instance's change is seen once its
        notification arrives (milliseconds after its commit)."""
        if self._own_write or not self._listening.is_set():
            self._own_write = False
            n = self._query("SELECT n FROM changes")[0]["n"]
            with self._vlock:
                self._seen = max(self._seen, n)
        with self._vlock:
            return self._seen

    def _listen(self) -> None:
        """LISTEN memscal_changes on a connection of its own; each notification carries the
        new counter. Reconnects after a lost connection (a server restart): until then
        version() reads the counter."""
        while not self._closing.is_set():
            try:
                db = _connect(self.dsn, wrap=False)
            except psycopg.Error:
                self._closing.wait(1.0)
                continue
            try:
                db.execute("LISTEN memscal_changes")
                self._listening.set()
                while not self._closing.is_set():
                    for note in db.notifies(timeout=0.25):
                        with self._vlock:
                            self._seen = max(self._seen, int(note.payload))
            except (psycopg.Error, ValueError):
                pass
            finally:
                self._listening.clear()
                db.close()

    # ------------------------------------------------------------------ instance
    def store_id(self) -> str:
        """The database's own id (``pg-<32 hex>``, made by migration 5): every instance on
        it gives the same one."""
        return self._query("SELECT value FROM store_meta WHERE key='store_id'")[0]["value"]

    def instance_id(self, wanted: str | None = None) -> str:
        """Register an instance (its start and last-seen time): ``wanted``, else a new
        ``memscal-<8 hex>``; returns it. A shared database keeps no id of its own: each
        instance keeps its id in its scratch folder (memscal.service.stores.instance_id)."""
        while True:
            value = wanted or f"memscal-{uuid.uuid4().hex[:8]}"
            n = self._tx(f"INSERT INTO instances VALUES (%s, {_NOW}, {_NOW}) ON CONFLICT (id) "
                         + ("DO UPDATE SET started_s=EXCLUDED.started_s, "
                            "last_seen_s=EXCLUDED.last_seen_s" if wanted else "DO NOTHING"),
                         (value,))
            if n:
                return value

    # ------------------------------------------------------------------ files
    def add_file(self, sha: str, kind: str, name: str, size: int, path: str,
                 details: dict) -> None:
        self._tx(f"INSERT INTO files VALUES (%s,%s,%s,%s,%s,{_NOW},%s) ON CONFLICT DO NOTHING",
                 (sha, kind, name, size, path, json.dumps(details)))

    # ------------------------------------------------------------------ uploads
    def upload_begin(self, sha: str, meta: dict) -> dict:
        """The session of upload ``sha``, created (offset 0, no parts) from ``meta`` (size,
        kind, suffix, name, owner) if absent; an existing one is returned unchanged."""
        with self._transaction() as db:
            db.execute(f"INSERT INTO uploads (sha256, size, kind, suffix, name, owner, "
                       f"created_s, updated_s) VALUES (%s,%s,%s,%s,%s,%s,{_NOW},{_NOW}) "
                       f"ON CONFLICT DO NOTHING",
                       (sha, int(meta["size"]), meta["kind"], meta.get("suffix", ""),
                        meta.get("name", ""), meta.get("owner", "")))
            row = db.execute("SELECT * FROM uploads WHERE sha256=%s", (sha,)).fetchone()
        return _upload_dict(row)

    def upload_advance(self, sha: str, expected_offset: int, new_offset: int,
                       part: dict) -> bool:
        """Compare-and-set: only if the stored offset is ``expected_offset``, set it to
        ``new_offset`` and append ``part`` to the parts. Returns whether it happened."""
        return self._tx(f"UPDATE uploads SET upload_offset=%s, parts = parts || "
                        f"jsonb_build_array(%s::jsonb), updated_s={_NOW} WHERE sha256=%s AND "
                        f"upload_offset=%s",
                        (new_offset, Jsonb(part), sha, expected_offset)) > 0

    def upload_bytes_of(self, owner: str) -> int:
        """The announced sizes of ``owner``'s upload sessions, summed (bytes)."""
        return self._query("SELECT COALESCE(SUM(size), 0)::bigint AS n FROM uploads WHERE "
                           "owner=%s", (owner,))[0]["n"]

    def uploads_idle(self, max_age_s: float, now: float | None = None) -> list[str]:
        """The shas of sessions not updated for more than ``max_age_s`` seconds before
        ``now`` (UNIX seconds; default: the database's present)."""
        rows = self._query(f"SELECT sha256 FROM uploads WHERE updated_s < COALESCE("
                           f"%s::float8, {_NOW}) - %s::float8 ORDER BY updated_s",
                           (now, float(max_age_s)))
        return [r["sha256"] for r in rows]

    # ------------------------------------------------------------------ jobs
    def create_job(self, kind: str, unit: str, log_sha: str, options: dict,
                   max_active: int, owner: str = "",
                   max_per_owner: int | None = None) -> dict | None:
        """Persist a queued job; None if ``max_active`` jobs are already queued or running
        (by all instances); QuotaError if ``owner`` has ``max_per_owner`` of them."""
        job_id = uuid.uuid4().hex[:16]
        with self._transaction() as db:
            db.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_QUEUE,))
            n = db.execute("SELECT COUNT(*) AS n FROM jobs WHERE state IN (%s,%s)",
                           ACTIVE).fetchone()["n"]
            if n >= max_active:
                return None
            if max_per_owner is not None:
                mine = db.execute("SELECT COUNT(*) AS n FROM jobs WHERE state IN (%s,%s) AND "
                                  "owner=%s", (*ACTIVE, owner)).fetchone()["n"]
                if mine >= max_per_owner:
                    raise QuotaError(f"{mine} jobs of {owner!r} are queued or running: its "
                                     f"share of the queue is {max_per_owner}")
            row = db.execute(f"INSERT INTO jobs (id, kind, unit, log_sha256, options, state, "
                             f"created_s, owner) VALUES (%s,%s,%s,%s,%s,'queued',{_NOW},%s) "
                             f"RETURNING *",
                             (job_id, kind, unit, log_sha, json.dumps(options), owner)
                             ).fetchone()
        return self._job_dict(row)

    def mark_running(self, job_id: str) -> None:
        """Run a job without a lease (a single instance: see ``claim_next``)."""
        self._tx(f"UPDATE jobs SET state='running', attempts=attempts+1, started_s={_NOW}, "
                 f"phase='starting', fraction=0, error=NULL, lease_owner=NULL, "
                 f"lease_expires_s=NULL WHERE id=%s", (job_id,))

    # ------------------------------------------------------------------ leases
    def claim_next(self, instance: str, lease_s: float) -> dict | None:
        """Take the oldest queued job no other instance is taking: running (attempts + 1),
        leased by ``instance`` for ``lease_s`` seconds. None if nothing is queued."""
        rows = self._tx_rows(
            f"WITH c AS (SELECT seq FROM jobs WHERE state='queued' ORDER BY seq LIMIT 1 "
            f"FOR UPDATE SKIP LOCKED) "
            f"UPDATE jobs j SET state='running', attempts=j.attempts+1, started_s={_NOW}, "
            f"phase='starting', fraction=0, error=NULL, lease_owner=%s, "
            f"lease_expires_s={_NOW} + %s::float8 FROM c WHERE j.seq=c.seq RETURNING j.*",
            (instance, float(lease_s)))
        return self._job_dict(rows[0]) if rows else None

    def renew_lease(self, job_id: str, instance: str, lease_s: float) -> bool:
        """Extend the lease of a running job of ``instance`` to ``lease_s`` seconds from
        now. False if the job is no longer running or leased by it: its worker must stop
        (another instance took it over, or it was cancelled)."""
        return self._tx(f"UPDATE jobs SET lease_expires_s={_NOW} + %s::float8 WHERE id=%s AND "
                        f"state='running' AND lease_owner=%s",
                        (float(lease_s), job_id, instance)) > 0

    # ------------------------------------------------------------------ running jobs
    def requeue_interrupted(self, max_attempts: int,
                            instance: str | None = None) -> tuple[list[str], list[str]]:
        """Jobs left ``running`` by a crash: queued again, or failed after max_attempts runs.
        In a shared database pass ``instance``: only its own and unleased jobs are taken
        (the others' expire by ``requeue_expired``); without it every running job is.
        Returns (requeued ids, failed ids)."""
        cond, arg = ("", ()) if instance is None else (
            " AND (lease_owner=%s OR lease_owner IS NULL)", (instance,))
        with self._transaction() as db:
            rows = db.execute("SELECT id, attempts FROM jobs WHERE state='running'" + cond
                              + " ORDER BY seq FOR UPDATE", arg).fetchall()
            again = [r["id"] for r in rows if r["attempts"] < max_attempts]
            failed = [r["id"] for r in rows if r["attempts"] >= max_attempts]
            if again:
                db.execute("UPDATE jobs SET state='queued', phase='requeued after restart', "
                           "lease_owner=NULL, lease_expires_s=NULL WHERE id = ANY(%s)",
                           (again,))
            if failed:
                db.execute(f"UPDATE jobs SET state='failed', error=%s, finished_s={_NOW}, "
                           f"lease_expires_s=NULL WHERE id = ANY(%s)",
                           (f"interrupted {max_attempts} times (service stopped while it "
                            f"ran)", failed))
        return again, failed

    # ------------------------------------------------------------------ results
    def promote(self, job_id: str) -> dict:
        """An operator's choice: a result (even a failed fit) may be its unit's latest, and
        is the newest from now on. Returns the result row; KeyError if there is none."""
        rows = self._tx_rows(f"UPDATE results SET promoted=1, finished_s={_NOW} WHERE "
                             f"job_id=%s RETURNING *", (job_id,))
        if not rows:
            raise KeyError(job_id)
        return dict(rows[0])

    def units(self) -> list[dict]:
        # units in byte order (COLLATE "C"), as SQLite sorts them
        return self._query(
            "SELECT u.unit, u.jobs, u.done, u.last_submitted_s, l.job_id AS latest_job, "
            "l.finished_s AS latest_finished_s FROM (SELECT unit, COUNT(*) AS jobs, "
            "COUNT(*) FILTER (WHERE state='done') AS done, MAX(created_s) AS "
            "last_submitted_s FROM jobs GROUP BY unit) u LEFT JOIN LATERAL (SELECT "
            f"r.job_id, r.finished_s FROM results r WHERE r.unit=u.unit AND {_LATEST_OK} "
            f"ORDER BY {_LATEST_ORDER} LIMIT 1) l ON TRUE ORDER BY u.unit COLLATE \"C\"")
