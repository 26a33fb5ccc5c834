"""Plan the runs of one program concurrently, and hand the plans back in program order.

A run of the tool path goes from rest to rest, so its plan does not depend on any other run: runs can be
planned on other cores (local processes) or other hosts (Celery sub-tasks, see
:mod:`modpkm_cnc.service.distributed`) while the caller samples and writes the earlier ones. Windows
inside one run stay sequential (each window starts where the previous one committed).

Any :class:`concurrent.futures.Executor`-like object with ``submit(fn, task) -> future`` and
``future.result()`` can plan: :func:`plan_task` is the function it runs, :class:`RunTask` (picklable)
its only argument.
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import os
import pickle
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.planning import kernels
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.topp import PlanOptions, RunPlan
from modpkm_cnc.planning.window import plan_run

if TYPE_CHECKING:
    from modpkm_cnc.kinematics import Machine
    from modpkm_cnc.path import Run


@dataclass(frozen=True)
class RunTask:
    """One run to plan: the run (program frame), the machine (with the run's tool length), the program
    zero in M (naxes,), the options and the G-code file name for errors."""

    run: Run
    machine: Machine
    origin: np.ndarray
    options: PlanOptions
    file: str

    def space(self) -> JointSpace:
        return JointSpace(self.run, self.machine, np.asarray(self.origin, dtype=float))


def plan_task(task: RunTask) -> RunPlan:
    """Plan one run (raises :class:`~modpkm_cnc.errors.PlanningError`). The plan comes back without its
    joint space: the caller has the run already, and a space does not need to travel."""
    plan = plan_run(task.run, task.machine, task.origin, task.options, file=task.file)
    return dataclasses.replace(plan, space=None)


def plan_tasks(tasks: list[RunTask]) -> list[RunPlan | ModpkmError]:
    """:func:`plan_task` of consecutive runs, one hand-over for all (a task costs ~1 ms of pickling and
    messaging, more than a short run's plan); up to the first that fails, whose error takes its place."""
    plans: list[RunPlan | ModpkmError] = []
    for task in tasks:
        try:
            plans.append(plan_task(task))
        except ModpkmError as exc:
            plans.append(exc)
            break
    return plans


def local_executor(processes: int) -> Executor:
    """``processes`` local planner processes. Forked while this process has a single thread (instant:
    the children inherit the loaded planner), from a fork server otherwise (forking a threaded process
    can copy a held lock)."""
    if threading.active_count() == 1:
        kernels.warm()  # loading the compiled kernels costs ~0.4 s: once here, not in every child
        ctx = multiprocessing.get_context("fork")
        parent: int | None = os.getpid()
    else:  # the children's parent is then the fork server, which exits with this process
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["modpkm_cnc.planning.parallel", "modpkm_cnc.planning.warm_kernels"])
        parent = None
    return ProcessPoolExecutor(processes, mp_context=ctx, initializer=_default_signals, initargs=(parent,))


def _default_signals(parent: int | None = None) -> None:
    """A planner process dies of SIGTERM (how a pool is stopped early), whatever its parent made of it,
    and gets one when its parent dies: a killed ``post`` or service worker (``kill -9``, the supervisor's
    kill of a worker that ignores a cancel) must not leave its planners running, 200 MB each.
    ``parent``: the pid the process was forked by, if known."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):  # no prctl: the pool's own shutdown still stops them
            return
        # The parent died before the line above (this process was adopted): nobody will send the
        # signal. Not "the parent is pid 1": in a container, post itself may be pid 1.
        if parent is not None and os.getppid() != parent:
            os._exit(0)


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def can_fork_planners() -> bool:
    """False inside a daemonic process (Python forbids it children), e.g. a Celery pool process."""
    return not multiprocessing.current_process().daemon


Item = Any  # a Run or a Stop of :func:`modpkm_cnc.path.build_path`


def plan_in_order(
    items: Iterable[Item], task_of: Callable[[Run], RunTask], *, is_run: Callable[[Item], bool],
    executor: Executor | Callable[[], Executor] | None, depth: int = 4, pieces: int = 0, start: int = 1,
    group: int = 0,
) -> Iterator[tuple[Item, RunPlan | None]]:
    """``(item, plan)`` for every item in order (``plan`` None for a stop).

    ``executor`` None: each run is planned here when it is reached. Otherwise ``depth`` runs are planned
    ahead on it, and more while the runs waiting hold at most ``pieces`` path pieces in all (up to
    ``8 * depth`` runs: while one planner works on a long run the others go on with the runs after it,
    and memory stays bounded by the pieces). A run reached before its planner started on it is planned
    here (so this is never slower than inline by more than the hand-over); a callable is called for the
    executor only once the runs waiting besides the longest hold ``start`` pieces, so a program of one
    run (or of one long run and a few short ones) never starts one: it would only wait. A failed run
    raises when it is reached in order, as it would inline; the runs planned ahead of it are cancelled.
    Consecutive runs go to the executor together until they hold ``group`` pieces (0: one run a task).
    The executor is the caller's to shut down (see :class:`LocalPool`).
    """
    if executor is None:
        for item in items:
            yield item, (plan_run(*_args(task_of(item))) if is_run(item) else None)
        return
    source = iter(items)
    # (item, task, None or (future, index of the run in the future's group, None: a task of its own))
    pending: deque[tuple[Item, RunTask | None, tuple[Any, int | None] | None]] = deque()
    waiting = weight = 0  # runs in ``pending`` and their path pieces
    pool: Executor | None = executor if isinstance(executor, Executor) else None
    exhausted = False

    def read_ahead() -> None:
        nonlocal waiting, weight, exhausted
        while not exhausted and (waiting < depth or (weight < pieces and waiting < 8 * depth)):
            try:
                item = next(source, _END)
                task = task_of(item) if item is not _END and is_run(item) else None
            except Exception as exc:  # noqa: BLE001 (raised again, in order)
                # a bad line further on is reported only once the runs before it are handed out, as
                # it would be inline: an earlier failure (planning, post-check) comes first
                pending.append((_Failed(exc), None, None))
                exhausted = True
                return
            if item is _END:
                exhausted = True
                return
            pending.append((item, task, None))
            if task is not None:
                waiting += 1
                weight += item.n_pieces
                submit_all(whole=True)  # at once: planners start while this process builds the path ahead

    def submit_all(whole: bool = False) -> None:
        """Hand the runs waiting to the executor in groups; with ``whole``, full groups only."""
        nonlocal pool
        if pool is None and getattr(executor, "pool", None) is not None:
            pool = executor()  # type: ignore[operator]  (started by the caller's other work)
        if pool is None:
            largest = max((item.n_pieces for item, task, _ in pending if task is not None), default=0)
            if weight - largest < start:  # what other processes could take off the longest run
                return
            pool = executor()  # type: ignore[operator]
        members: list[int] = []
        size = 0
        for i, (item, task, slot) in enumerate(pending):
            if task is None or slot is not None:
                continue
            members.append(i)
            size += item.n_pieces
            if size >= group:
                send(members)
                members, size = [], 0
        if members and not whole:
            send(members)

    def send(members: list[int]) -> None:
        tasks = [pending[i][1] for i in members]
        if len(tasks) == 1:  # what any executor takes (the distributed service's plans plan_task only)
            pending[members[0]] = (pending[members[0]][0], tasks[0],
                                   (pool.submit(plan_task, _for(pool, tasks[0])), None))
            return
        future = pool.submit(plan_tasks, _for(pool, tasks))
        for n, i in enumerate(members):
            pending[i] = (pending[i][0], pending[i][1], (future, n))

    try:
        read_ahead()
        submit_all()
        while pending:
            item, task, slot = pending.popleft()
            if isinstance(item, _Failed):
                raise item.error
            plan = None
            if task is not None:
                waiting -= 1
                weight -= item.n_pieces
                # Not started anywhere yet (or a single run in view): plan it here rather than wait
                # idle for it; the planners meanwhile work on the runs ahead (the rest of its group
                # goes out again).
                if slot is None or slot[0].cancel():
                    if slot is not None:
                        for i, (other, other_task, other_slot) in enumerate(pending):
                            if other_slot is not None and other_slot[0] is slot[0]:
                                pending[i] = (other, other_task, None)
                    plan = plan_run(*_args(task))
                else:
                    future, n = slot
                    result = future.result() if n is None else future.result()[n]
                    if isinstance(result, ModpkmError):
                        raise result
                    plan = dataclasses.replace(result, space=task.space())
            read_ahead()
            submit_all()  # keep the planners busy while the caller samples this one
            yield item, plan
    finally:
        for _, _, slot in pending:
            if slot is not None:
                slot[0].cancel()


_END = object()


@dataclass(frozen=True)
class _Failed:
    """Where reading the items failed: raised when reached."""

    error: Exception


class LocalPool:
    """``processes`` local planner processes (:func:`local_executor`), started when first called for and
    stopped by :meth:`close`: the runs of a job and the rendering of its stream share them."""

    def __init__(self, processes: int) -> None:
        self.processes = int(processes)
        self.pool: Executor | None = None

    def __call__(self) -> Executor:
        if self.pool is None:
            self.pool = local_executor(self.processes)
        return self.pool

    def close(self, finished: bool) -> None:
        """Shut the processes down; after a failure or a cancel, without waiting for work in flight."""
        if self.pool is not None:
            _shutdown(self.pool, finished)
            self.pool = None


class InOrder:
    """Calls ``fn(*args)`` submitted one after another, on an executor or here, and hands the results
    back in submission order (the first failure raises when its turn comes).

    ``executor`` None: each call runs when its result is asked for. Otherwise a callable giving the
    executor (such as :class:`LocalPool`), called once ``start`` calls wait or its pool is up. Every
    call waiting is submitted; :meth:`ready` takes results until at most ``depth`` are left (so that
    finished results do not pile up), and a call whose turn comes before any process started on it
    runs here instead of waiting idle.
    """

    def __init__(self, fn: Callable, executor: Callable[[], Executor] | None, depth: int,
                 start: int = 2) -> None:
        self.fn, self.executor, self.depth, self.start = fn, executor, max(1, int(depth)), int(start)
        self._pending: deque[tuple[tuple, Any]] = deque()  # (args, future or None)

    def submit(self, *args: Any) -> None:
        self._pending.append((args, None))
        if self.executor is None:
            return
        if len(self._pending) >= self.start or getattr(self.executor, "pool", None) is not None:
            pool = self.executor()
            for i, (waiting, future) in enumerate(self._pending):
                if future is None:
                    self._pending[i] = (waiting, pool.submit(_call, _for(pool, (self.fn, waiting))))

    def ready(self) -> Iterator[Any]:
        """Results whose turn has come: every finished one at the head, and more (waiting for them) while
        over ``depth`` are pending."""
        while self._pending and (len(self._pending) > self.depth or self._head_done()):
            yield self._take()

    def drain(self) -> Iterator[Any]:
        """Every remaining result, in order."""
        while self._pending:
            yield self._take()

    def cancel(self) -> None:
        """Forget what has not started."""
        for _, future in self._pending:
            if future is not None:
                future.cancel()
        self._pending.clear()

    def _head_done(self) -> bool:
        future = self._pending[0][1]
        return self.executor is None or (future is not None and future.done())

    def _take(self) -> Any:
        args, future = self._pending.popleft()
        if future is None or future.cancel():
            return self.fn(*args)
        return future.result()


def _call(job: tuple[Callable, tuple]) -> Any:
    fn, args = job
    return fn(*args)


def _for(pool: Executor, obj: Any) -> Any:
    """``obj`` as ``pool`` should get it: pickled now for local processes (see :class:`_Pickled`)."""
    return _Pickled(obj) if isinstance(pool, ProcessPoolExecutor) else obj


class _Pickled:
    """A task pickled now, in this thread; it unpickles as the task itself. A ProcessPoolExecutor
    pickles its arguments later, on a feeder thread, while this thread samples the runs before: filling
    a lazily cached attribute of an object the task shares (the machine's geometry) then broke the
    pickling ("dictionary changed size during iteration")."""

    def __init__(self, task: Any) -> None:
        self.data = pickle.dumps(task, protocol=pickle.HIGHEST_PROTOCOL)

    def __reduce__(self):
        return pickle.loads, (self.data,)


def _shutdown(pool: Executor, finished: bool) -> None:
    """Shut our own pool down; after a failure or a cancel, without waiting for a long run in flight."""
    if finished or not isinstance(pool, ProcessPoolExecutor):
        pool.shutdown(wait=True, cancel_futures=True)
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public way to stop them
    results = getattr(pool, "_result_queue", None)  # shutdown() forgets it
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(5)
    # A process killed while sending a result leaves half a message in the result pipe: the pool's
    # manager thread then waits for the rest forever, and exit joins that thread. With every child gone
    # only this process still holds the pipe's write end; closing it turns the wait into an end of file.
    writer = getattr(results, "_writer", None)
    if writer is not None and not any(p.is_alive() for p in processes):
        writer.close()


def _args(task: RunTask) -> tuple:
    return task.run, task.machine, task.origin, task.options, task.file
