"""Worker processes: claim jobs from the store, run the pipeline's ``post``, record how they ended.

Workers are ``spawn`` processes (no state inherited from the API process) that poll the SQLite queue.
Progress and cancellation go through the store only. A worker stops on its own when its parent (the
server) is gone, so after a ``kill -9`` of the server no orphan keeps writing; a restarted server
re-queues what was running (:meth:`JobStore.recover`) and the owner token keeps any straggler from
touching the new attempt. Results go to a :class:`~modpkm_cnc.service.results.ResultStore` (here the folder
``<results>/<job id>/<owner token>.mcap``), written by the pipeline atomically and named in the job
row only when the job succeeded.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from modpkm_cnc.errors import Cancelled, ModpkmError
from modpkm_cnc.service.pipeline import Pipeline, load_pipeline
from modpkm_cnc.service.results import FolderResults, ResultStore
from modpkm_cnc.service.store import Job, JobStore

log = logging.getLogger("modpkm_cnc.service")

PROGRESS_EVERY = 0.2  # s between progress writes of one job (stage changes are written at once)
CANCEL_EVERY = 0.1  # s between cancellation checks of one job


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs; plain data, so it pickles into a ``spawn`` process."""

    db_path: str
    results_dir: str
    pipeline: str | None = None  # "module:attribute"; None = the real postprocessor
    parent_pid: int = 0
    poll: float = 0.1  # s between queue polls when idle
    planners: int = 1  # processes planning the runs of one job


def error_info(exc: BaseException) -> dict[str, Any]:
    """The structured error a client sees: type, message and the location attributes it carries."""
    if not isinstance(exc, ModpkmError):
        return {"type": "InternalError", "message": "internal error in the postprocessor (see the log)"}
    info: dict[str, Any] = {"type": type(exc).__name__, "message": str(exc)}
    for key in ("file", "line", "col", "key", "index", "what", "value", "bound", "unit"):
        value = getattr(exc, key, None)
        if value not in (None, "") and not (isinstance(value, float) and value != value):
            info[key] = value
    return info


class _Reporter:
    """The ``progress`` and ``cancelled`` callbacks of one job, throttled so the store is not hammered."""

    def __init__(self, store: JobStore, job: Job, alive: Callable[[], bool]) -> None:
        self.store, self.job, self.alive = store, job, alive
        self.stages: dict[str, float] = {}
        self.stage: str | None = None
        self._written = self._checked = 0.0
        self._stop = False

    def progress(self, stage: str, fraction: float) -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        new_stage = stage != self.stage
        if new_stage:  # stages run one after the other: a new one means the others are done
            self.stages = dict.fromkeys(self.stages, 1.0)
        self.stage, self.stages[stage] = stage, fraction
        now = time.monotonic()
        if new_stage or fraction >= 1.0 or now - self._written >= PROGRESS_EVERY:
            self._written = now
            self.store.report_progress(self.job, stage, self.stages)

    def cancelled(self) -> bool:
        now = time.monotonic()
        if not self._stop and now - self._checked >= CANCEL_EVERY:
            self._checked = now
            self._stop = not self.alive() or self.store.should_stop(self.job)
        return self._stop


def run_job(store: JobStore, pipeline: Pipeline, job: Job, results: ResultStore | Path,
            alive: Callable[[], bool] = lambda: True) -> bool:
    """Run one claimed job to its end state; False if the job was taken away from this worker.
    ``results``: the results store (a folder path means :class:`FolderResults` there)."""
    if isinstance(results, str | os.PathLike):
        results = FolderResults(Path(results))
    output = results.output_path(job.id, job.owner or "result")
    reporter = _Reporter(store, job, alive)
    try:
        summary = pipeline.post(job.program_name, job.machine, output, text=job.program or "",
                                options=job.options, progress=reporter.progress,
                                cancelled=reporter.cancelled)
        if not output.is_file():
            raise ModpkmError("the postprocessor finished without writing a result")
        name = results.publish(job.id, output)
    except Cancelled:
        results.discard(job.id, output)
        if not alive():  # not a user's cancel: the server is gone and its successor re-queues the job
            return False
        return store.finish(job, "cancelled")
    except Exception as exc:  # a failed job must never take the worker down
        results.discard(job.id, output)
        if not isinstance(exc, ModpkmError):
            log.exception("job %s: unexpected error", job.id)
        return store.finish(job, "failed", error=error_info(exc))
    done = store.finish(job, "succeeded", summary=summary, result=name)
    if not done:
        results.discard(job.id, output)
    return done


def worker_main(config: WorkerConfig) -> None:
    """Entry point of a worker process: claim and run jobs until the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker %(process)d %(message)s")
    store = JobStore(config.db_path, durable=False)
    pipeline = load_pipeline(config.pipeline, config.planners)
    results = Path(config.results_dir)

    def alive() -> bool:
        return os.getppid() == config.parent_pid

    while alive():
        job = store.claim(os.getpid())
        if job is None:
            time.sleep(config.poll)
            continue
        log.info("job %s: attempt %d on %s", job.id, job.attempts, job.machine)
        run_job(store, pipeline, job, results, alive)


class WorkerPool:
    """``count`` worker processes, kept alive by a supervisor thread.

    The supervisor re-queues the job of a worker that died and starts a new one, and kills a worker
    whose job has not honoured a cancel within ``cancel_grace`` seconds (the job then ends cancelled).
    """

    def __init__(self, store: JobStore, config: WorkerConfig, count: int, *, max_attempts: int = 3,
                 cancel_grace: float = 10.0) -> None:
        self.store, self.count = store, count
        self.config = dataclasses.replace(config, parent_pid=os.getpid())
        self.max_attempts, self.cancel_grace = max_attempts, cancel_grace
        self._ctx = multiprocessing.get_context("spawn")
        self._procs: list[multiprocessing.process.BaseProcess] = []
        self._born: list[float] = []  # monotonic start time of each slot's process
        self._backoff: list[float] = []  # s to wait before respawning a slot whose worker died young
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._supervise, name="worker-supervisor", daemon=True)

    def start(self) -> None:
        self._procs = [self._spawn() for _ in range(self.count)]
        self._born = [time.monotonic()] * self.count
        self._backoff = [0.0] * self.count
        self._thread.start()

    def _spawn(self) -> multiprocessing.process.BaseProcess:
        # A worker planning on several processes must be allowed children: then it is not a daemon,
        # and stops on its own when the server is gone, or when stop() terminates it.
        p = self._ctx.Process(target=worker_main, args=(self.config,), name="modpkm-worker",
                              daemon=self.config.planners == 1)
        p.start()
        return p

    def alive(self) -> int:
        return sum(p.is_alive() for p in self._procs)

    def _supervise(self) -> None:
        while not self._stop.wait(0.5):
            try:
                self._check()
            except Exception:  # keep supervising through a locked database or the like
                log.exception("worker supervisor")

    def _check(self) -> None:
        pids = {p.pid: p for p in self._procs}
        for job_id, pid in self.store.cancels_overdue(self.cancel_grace):
            if pid in pids and pids[pid].is_alive():
                log.warning("job %s ignored its cancel for %.0f s: killing worker %d", job_id,
                            self.cancel_grace, pid)
                pids[pid].kill()
                pids[pid].join(5)
        now = time.monotonic()
        for i, p in enumerate(self._procs):
            if p.is_alive() or self._stop.is_set() or now < self._born[i] + self._backoff[i]:
                continue
            n = self.store.recover(self.max_attempts, worker_pid=p.pid,
                                   reason=f"the worker died (exit code {p.exitcode}) during the job")
            log.warning("worker %d exited (%s); %d job(s) recovered", p.pid, p.exitcode, n)
            # A worker that cannot even start must not be respawned in a tight loop.
            young = now - self._born[i] < 5.0
            self._backoff[i] = min(60.0, 2 * self._backoff[i] + 1.0) if young else 0.0
            self._procs[i], self._born[i] = self._spawn(), now

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2)
        for p in self._procs:
            p.terminate()
        for p in self._procs:
            p.join(5)
            if p.is_alive():
                p.kill()
        # A job interrupted by the shutdown is picked up again at the next start.
        self.store.recover(self.max_attempts, reason="the server stopped during the job")


def clean_results(store: JobStore, results_dir: Path) -> None:
    """Remove every file under ``results_dir`` that no succeeded job names (partial or orphaned output)."""
    keep = store.results()
    for folder in results_dir.iterdir() if results_dir.is_dir() else ():
        if not folder.is_dir():
            folder.unlink()
            continue
        for f in folder.iterdir():
            if (folder.name, f.name) not in keep:
                shutil.rmtree(f) if f.is_dir() else f.unlink()
        if not any(folder.iterdir()):
            folder.rmdir()
