"""The distributed backend: the same job service with jobs run by Celery workers over Redis.

Hosts: Redis (broker, Celery results and the job store, :mod:`~modpkm_cnc.service.redis_store`), one
or more API hosts (``modpkm-cnc serve --backend celery``) and worker hosts (``modpkm-cnc worker``), all
sharing one results folder (``--data-dir``, e.g. an NFS mount).

A job's Celery message (queue ``modpkm.jobs``) only wakes a worker up: the store decides who runs the
job (:meth:`RedisJobStore.claim`), the running worker keeps a heartbeat, and the API's reaper gives
jobs of lost workers back to the queue (or fails them after ``max_attempts``), whatever Celery
redelivers. Messages are acknowledged late, one prefetched per process. The runs of a job are planned
as sub-tasks on a second queue, ``modpkm.runs``, served by other processes (``modpkm-cnc worker``
starts one Celery node per queue), so a job waiting for its runs can never hold the process that
would plan them. A run whose sub-task fails for a reason other than the plan itself (a lost worker, a
timeout) is planned in the job's own process.

Sub-tasks carry runs and plans as pickles: the broker must be reachable only by the service's hosts
(as for any Celery deployment that moves Python objects).
"""

from __future__ import annotations

import functools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from celery import Celery
from celery.signals import worker_ready, worker_shutdown

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.planning.parallel import RunTask, plan_task
from modpkm_cnc.service.pipeline import load_pipeline
from modpkm_cnc.service.redis_store import RedisJobStore

log = logging.getLogger("modpkm_cnc.service")

JOBS, RUNS = "modpkm.jobs", "modpkm.runs"


@dataclass(frozen=True)
class Config:
    """Settings every host of one deployment shares (worker hosts get them from the environment)."""

    broker: str = "redis://127.0.0.1:6379/0"
    data_dir: Path = Path("modpkm-data")  # results in <data_dir>/results, shared by every host
    pipeline: str | None = None  # "module:attribute" stand-in; None = the real postprocessor
    max_attempts: int = 3  # attempts of a job whose worker is lost before it fails
    heartbeat: float = 2.0  # s between heartbeats of a running job
    stale: float = 30.0  # s without a heartbeat after which the job's worker counts as lost
    run_timeout: float = 900.0  # s to wait for a run's sub-task before planning it in the job

    @property
    def results(self) -> Path:
        return self.data_dir / "results"

    def environ(self) -> dict[str, str]:
        env = {"MODPKM_BROKER": self.broker, "MODPKM_DATA_DIR": str(self.data_dir),
               "MODPKM_MAX_ATTEMPTS": str(self.max_attempts), "MODPKM_HEARTBEAT": str(self.heartbeat),
               "MODPKM_STALE": str(self.stale), "MODPKM_RUN_TIMEOUT": str(self.run_timeout)}
        if self.pipeline:
            env["MODPKM_PIPELINE"] = self.pipeline
        return env

    @classmethod
    def from_environ(cls) -> Config:
        e, d = os.environ, cls()
        return cls(broker=e.get("MODPKM_BROKER", d.broker),
                   data_dir=Path(e.get("MODPKM_DATA_DIR", d.data_dir)),
                   pipeline=e.get("MODPKM_PIPELINE") or None,
                   max_attempts=int(e.get("MODPKM_MAX_ATTEMPTS", d.max_attempts)),
                   heartbeat=float(e.get("MODPKM_HEARTBEAT", d.heartbeat)),
                   stale=float(e.get("MODPKM_STALE", d.stale)),
                   run_timeout=float(e.get("MODPKM_RUN_TIMEOUT", d.run_timeout)))

    def store(self) -> RedisJobStore:
        return RedisJobStore(self.broker, stale=self.stale)


def make_celery(broker: str) -> Celery:
    app = Celery("modpkm_cnc", broker=broker, backend=broker, set_as_current=False)
    app.conf.update(
        task_acks_late=True,  # a worker that dies before the end leaves the message to be redelivered
        worker_prefetch_multiplier=1,  # jobs are long: no process holds a second one hostage
        task_reject_on_worker_lost=False,  # the store's reaper re-queues, counting attempts
        task_serializer="pickle", result_serializer="pickle", accept_content=["pickle", "json"],
        task_routes={"modpkm.run_job": {"queue": JOBS}, "modpkm.plan_run": {"queue": RUNS}},
        task_default_queue=JOBS, result_expires=3600, broker_connection_retry_on_startup=True,
        broker_transport_options={"visibility_timeout": 6 * 3600},  # the reaper, not Celery, recovers
        worker_send_task_events=False, task_send_sent_event=False, worker_hijack_root_logger=False,
    )
    return app


CONFIG = Config.from_environ()
celery_app = make_celery(CONFIG.broker)  # what ``celery -A modpkm_cnc.service.distributed`` runs


def configure(config: Config) -> None:
    """Point this process's Celery app at ``config.broker`` (an API host given ``--broker``)."""
    global CONFIG
    CONFIG = config
    celery_app.conf.broker_url = celery_app.conf.result_backend = config.broker


class CeleryPlanners(Executor):
    """Plans runs as ``modpkm.plan_run`` sub-tasks (an executor for :func:`modpkm_cnc.planning.post`)."""

    _max_workers = 4  # post() plans twice this many runs ahead

    def __init__(self, app: Celery, timeout: float) -> None:
        self.app, self.timeout = app, timeout

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> _Remote:
        assert fn is plan_task and len(args) == 1 and not kwargs
        return _Remote(self.app.send_task("modpkm.plan_run", args=args, queue=RUNS), args[0], self.timeout)


class _Remote:
    """A run planned elsewhere, or here if the sub-task fails for another reason than the plan."""

    def __init__(self, result: Any, task: RunTask, timeout: float) -> None:
        self.async_result, self.task, self.timeout = result, task, timeout

    def result(self):
        try:
            return self.async_result.get(timeout=self.timeout, disable_sync_subtasks=False)
        except ModpkmError:
            raise  # the run itself cannot be planned: the same error as inline
        except Exception as exc:
            log.warning("run sub-task %s: %s: planning the run here", self.async_result.id, exc)
            return plan_task(self.task)
        finally:
            self.async_result.forget()

    def cancel(self) -> bool:
        """Revoke the sub-task if no worker has started it (True: the caller plans the run itself)."""
        if self.async_result.state != "PENDING":
            return False
        self.async_result.revoke()
        return True


class _Heartbeat:
    """Refreshes a running job's heartbeat from a thread (a long plan step reports no progress)."""

    def __init__(self, store: RedisJobStore, job, every: float) -> None:
        self.store, self.job, self.every = store, job, every
        self.stop, self.lost = threading.Event(), False
        self.thread = threading.Thread(target=self._beat, name="job-heartbeat", daemon=True)

    def _beat(self) -> None:
        while not self.stop.wait(self.every):
            try:
                self.lost = not self.store.heartbeat(self.job)
            except Exception as exc:  # the broker restarting: beat again when it is back
                log.warning("job %s: heartbeat failed: %s", self.job.id, exc)

    def __enter__(self) -> _Heartbeat:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()


@functools.cache
def _worker_state() -> tuple[Config, RedisJobStore, Any]:
    """What a worker process keeps from job to job: settings, store connection, loaded machines."""
    config = Config.from_environ()
    planners = CeleryPlanners(celery_app, config.run_timeout)
    return config, config.store(), load_pipeline(config.pipeline, planners)


@celery_app.task(name="modpkm.run_job", acks_late=True, ignore_result=True)
def run_job_task(job_id: str) -> str:
    """Run one job if the store gives it to this process; returns how it went (for the log)."""
    from modpkm_cnc.service.jobs import run_job

    config, store, pipeline = _worker_state()
    what, job = store.claim(job_id, os.getpid(), config.max_attempts)
    if job is None:
        log.info("job %s: not run here (%s)", job_id, what)
        return what
    log.info("job %s: attempt %d on %s", job.id, job.attempts, job.machine)
    with _Heartbeat(store, job, config.heartbeat) as beat:
        done = run_job(store, pipeline, job, config.results, alive=lambda: not beat.lost)
    return "done" if done else "lost"


@celery_app.task(name="modpkm.plan_run", acks_late=True, track_started=True,
                 resultrepr_maxsize=80)  # a plan is no log line
def plan_run_task(task: RunTask):
    return plan_task(task)


# --- worker hosts ------------------------------------------------------------------------------------

_WORKER_TTL = 10.0  # s a worker host's presence key lives without being refreshed


@worker_ready.connect
def _announce(sender: Any = None, **_: Any) -> None:
    """A node of a worker host keeps a presence key ``<prefix>node:<node name>`` while it lives
    (``GET /healthz`` counts the jobs nodes)."""
    store, name = CONFIG.store(), str(getattr(sender, "hostname", "") or socket.gethostname())
    key, stop = f"{store.prefix}node:{name}", threading.Event()

    def beat() -> None:
        while not stop.wait(_WORKER_TTL / 3):
            try:
                store.redis.set(key, os.getpid(), ex=int(_WORKER_TTL))
            except Exception as exc:
                log.warning("node presence: %s", exc)

    store.redis.set(key, os.getpid(), ex=int(_WORKER_TTL))
    threading.Thread(target=beat, name="node-presence", daemon=True).start()
    worker_shutdown.connect(lambda **_: stop.set(), weak=False)


def worker_hosts(store: RedisJobStore) -> int:
    """Worker hosts (their jobs nodes) alive now."""
    return sum(1 for _ in store.redis.scan_iter(f"{store.prefix}node:jobs-*"))


def dispatch(job_id: str) -> None:
    """Send the wake-up message of a queued job."""
    celery_app.send_task("modpkm.run_job", args=[job_id], queue=JOBS)


class Reaper:
    """The API side's watch over running jobs: jobs of lost workers go back to the queue."""

    def __init__(self, store: RedisJobStore, max_attempts: int, every: float) -> None:
        self.store, self.max_attempts, self.every = store, max_attempts, every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="job-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            try:
                for job_id in self.store.reap(self.max_attempts):
                    log.warning("job %s: its worker was lost; queued again", job_id)
                    dispatch(job_id)
            except Exception as exc:  # the broker restarting: try again next time
                log.warning("reaper: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2 * self.every + 1)


def run_worker_host(config: Config, jobs: int, planners: int, name: str | None = None, *,
                    allow_root: bool = False) -> int:
    """Run a worker host until it is stopped: one Celery node for jobs (``jobs`` processes) and one
    for the runs of jobs (``planners`` processes). Returns the exit status."""
    config.results.mkdir(parents=True, exist_ok=True)
    host = name or f"{socket.gethostname()}-{os.getpid()}"
    env = {**os.environ, **config.environ(), **({"C_FORCE_ROOT": "1"} if allow_root else {})}
    nodes = [(JOBS, jobs, f"jobs-{host}@%h"), (RUNS, planners, f"runs-{host}@%h")]
    procs = [
        subprocess.Popen([sys.executable, "-m", "celery", "-A", "modpkm_cnc.service.distributed:celery_app",
                          "worker", "-Q", queue, "-c", str(count), "-n", node, "--prefetch-multiplier", "1",
                          "-O", "fair", "--without-gossip", "--without-mingle", "--without-heartbeat",
                          "-l", "INFO"], env=env)
        for queue, count, node in nodes
    ]

    def stop(signum: int, _frame: Any) -> None:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    while all(p.poll() is None for p in procs):  # a host without one of its nodes is no host
        time.sleep(0.5)
    stop(signal.SIGTERM, None)
    codes = [p.wait() for p in procs]
    return max(abs(c) for c in codes)
