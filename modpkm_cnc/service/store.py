"""The job store: one SQLite file (WAL, full sync) shared by the API process and the worker processes.

A job row is the whole truth about a job: the queue is ``state = 'queued'`` ordered by ``seq``; a worker
claims a job in one immediate transaction and gets an ``owner`` token; progress, the result and the end
state are written only with that token, so a worker that lost its job (crash recovery re-queued it)
cannot overwrite the new attempt. Times are Unix seconds (UTC).
"""

from __future__ import annotations

import json
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from modpkm_cnc.errors import ModpkmError

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    machine TEXT NOT NULL,
    program_name TEXT NOT NULL,
    program TEXT NOT NULL,
    options TEXT NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    worker_pid INTEGER,
    cancel_requested REAL,
    stage TEXT,
    progress TEXT NOT NULL DEFAULT '{}',
    summary TEXT,
    error TEXT,
    result TEXT
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
"""

_COLUMNS = ("id, state, machine, program_name, options, created, started, finished, attempts, owner, "
            "worker_pid, cancel_requested, stage, progress, summary, error, result")


class QueueFull(ModpkmError):
    """The queue already holds the configured maximum of waiting jobs."""


@dataclass(frozen=True)
class Job:
    """One job row (``program`` only when asked for)."""

    id: str
    state: str
    machine: str
    program_name: str
    options: dict[str, Any]
    created: float
    started: float | None
    finished: float | None
    attempts: int
    owner: str | None
    worker_pid: int | None
    cancel_requested: float | None
    stage: str | None
    progress: dict[str, float]
    summary: dict[str, Any] | None
    error: dict[str, Any] | None
    result: str | None
    program: str | None = None


def _job(row: sqlite3.Row) -> Job:
    d = dict(row)
    for key in ("options", "progress", "summary", "error"):
        d[key] = json.loads(d[key]) if d[key] is not None else None
    return Job(**d)


class JobStore:
    """Thread-safe access to the job database at ``path`` (one connection per thread).

    ``durable``: every commit is fsynced (the API side: a 202 means the job survives even a power cut;
    about 5 ms per submission here). Workers use ``durable=False``: their commits survive a crash of
    any process, and one lost to a power cut only makes the job run again.
    """

    def __init__(self, path: str | Path, *, durable: bool = True) -> None:
        self.path = Path(path)
        self._sync = "FULL" if durable else "NORMAL"
        self._local = threading.local()
        self._db().executescript(_SCHEMA)

    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode=WAL")
            db.execute(f"PRAGMA synchronous={self._sync}")
            self._local.db = db
        return db

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """An immediate (write-locking) transaction, committed on success."""
        db = self._db()
        db.execute("BEGIN IMMEDIATE")
        try:
            yield db
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    # --- the API side -------------------------------------------------------------------------------

    def submit(self, machine: str, program_name: str, program: str, options: Mapping[str, Any],
               max_queue: int) -> Job:
        """Commit a new queued job (unguessable id); :class:`QueueFull` if ``max_queue`` are waiting."""
        job_id = secrets.token_urlsafe(16)
        with self._tx() as db:
            (waiting,) = db.execute("SELECT count(*) FROM jobs WHERE state = 'queued'").fetchone()
            if waiting >= max_queue:
                raise QueueFull(f"the queue is full ({waiting} jobs waiting)")
            db.execute(
                "INSERT INTO jobs (id, state, machine, program_name, program, options, created) "
                "VALUES (?, 'queued', ?, ?, ?, ?, ?)",
                (job_id, machine, program_name, program, json.dumps(dict(options)), time.time()),
            )
        job = self.get(job_id)
        assert job is not None
        return job

    def get(self, job_id: str, *, with_program: bool = False) -> Job | None:
        cols = _COLUMNS + (", program" if with_program else "")
        row = self._db().execute(f"SELECT {cols} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return _job(row) if row else None

    def page(self, *, state: str | None = None, limit: int = 50, offset: int = 0) -> tuple[list[Job], int]:
        """Newest first; also the total count of the selection."""
        where, args = ("WHERE state = ?", (state,)) if state else ("", ())
        db = self._db()
        rows = db.execute(f"SELECT {_COLUMNS} FROM jobs {where} ORDER BY seq DESC LIMIT ? OFFSET ?",
                          (*args, limit, offset)).fetchall()
        (total,) = db.execute(f"SELECT count(*) FROM jobs {where}", args).fetchone()
        return [_job(r) for r in rows], total

    def counts(self) -> dict[str, int]:
        rows = self._db().execute("SELECT state, count(*) FROM jobs GROUP BY state").fetchall()
        return {s: 0 for s in STATES} | {s: n for s, n in rows}

    def request_cancel(self, job_id: str) -> Job | None:
        """Cancel a queued job now, flag a running one for its worker; terminal jobs stay as they are."""
        now = time.time()
        with self._tx() as db:
            db.execute("UPDATE jobs SET state = 'cancelled', finished = ? WHERE id = ? AND state = 'queued'",
                       (now, job_id))
            db.execute("UPDATE jobs SET cancel_requested = ? WHERE id = ? AND state = 'running' "
                       "AND cancel_requested IS NULL", (now, job_id))
        return self.get(job_id)

    # --- the worker side ----------------------------------------------------------------------------

    def claim(self, worker_pid: int) -> Job | None:
        """Take the oldest queued job: it becomes ``running`` under a fresh owner token."""
        owner = secrets.token_hex(8)
        with self._tx() as db:
            row = db.execute("SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1").fetchone()
            if row is None:
                return None
            db.execute(
                "UPDATE jobs SET state = 'running', owner = ?, worker_pid = ?, attempts = attempts + 1, "
                "started = ?, stage = NULL, progress = '{}' WHERE id = ?",
                (owner, worker_pid, time.time(), row["id"]),
            )
        return self.get(row["id"], with_program=True)

    def report_progress(self, job: Job, stage: str, progress: Mapping[str, float]) -> None:
        with self._tx() as db:
            db.execute("UPDATE jobs SET stage = ?, progress = ? WHERE id = ? AND owner = ?",
                       (stage, json.dumps(dict(progress)), job.id, job.owner))

    def should_stop(self, job: Job) -> bool:
        """True when a cancel was requested or the job is no longer this worker's."""
        row = self._db().execute("SELECT owner, cancel_requested, state FROM jobs WHERE id = ?",
                                 (job.id,)).fetchone()
        return row is None or row["owner"] != job.owner or row["state"] != "running" or \
            row["cancel_requested"] is not None

    def finish(self, job: Job, state: str, *, summary: Mapping[str, Any] | None = None,
               error: Mapping[str, Any] | None = None, result: str | None = None) -> bool:
        """End the job if it is still this worker's; False if it was taken away meanwhile."""
        assert state in TERMINAL
        with self._tx() as db:
            cur = db.execute(
                "UPDATE jobs SET state = ?, finished = ?, summary = ?, error = ?, result = ? "
                "WHERE id = ? AND owner = ? AND state = 'running'",
                (state, time.time(), json.dumps(summary) if summary is not None else None,
                 json.dumps(error) if error is not None else None, result, job.id, job.owner),
            )
        return cur.rowcount == 1

    # --- recovery -----------------------------------------------------------------------------------

    def recover(self, max_attempts: int, *, worker_pid: int | None = None, reason: str = "") -> int:
        """Running jobs (all, or those of one dead worker) whose worker is gone: cancelled if a cancel
        was requested, re-queued while ``attempts < max_attempts``, else failed with ``reason``."""
        only = "AND worker_pid = ?" if worker_pid is not None else ""
        args = (worker_pid,) if worker_pid is not None else ()
        error = json.dumps({"type": "Interrupted", "message": reason or "the worker stopped during the job"})
        now = time.time()
        with self._tx() as db:
            n = db.execute(f"UPDATE jobs SET state = 'cancelled', finished = ?, owner = NULL "
                           f"WHERE state = 'running' AND cancel_requested IS NOT NULL {only}",
                           (now, *args)).rowcount
            n += db.execute(f"UPDATE jobs SET state = 'queued', owner = NULL, worker_pid = NULL "
                            f"WHERE state = 'running' AND attempts < ? {only}",
                            (max_attempts, *args)).rowcount
            n += db.execute(f"UPDATE jobs SET state = 'failed', finished = ?, owner = NULL, error = ? "
                            f"WHERE state = 'running' {only}", (now, error, *args)).rowcount
        return n

    def cancels_overdue(self, grace: float) -> list[tuple[str, int]]:
        """(job id, worker pid) of running jobs whose cancel was requested more than ``grace`` s ago."""
        rows = self._db().execute(
            "SELECT id, worker_pid FROM jobs WHERE state = 'running' AND cancel_requested < ?",
            (time.time() - grace,)).fetchall()
        return [(r["id"], r["worker_pid"]) for r in rows]

    def results(self) -> set[tuple[str, str]]:
        """(job id, result file name) of every succeeded job."""
        rows = self._db().execute("SELECT id, result FROM jobs WHERE result IS NOT NULL").fetchall()
        return {(r["id"], r["result"]) for r in rows}
