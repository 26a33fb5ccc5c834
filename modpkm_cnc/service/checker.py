"""G-code checks before queueing, in a few ``spawn`` processes with a time limit.

Interpreting a program is CPU-bound (a 3 MB program takes seconds, a hostile ``while`` loop much more),
so it must not run in the API process: each check goes to an idle checker process over a pipe; a check
that overruns ``timeout`` has its process killed and replaced. At most ``count`` checks run at once;
further submissions wait for a free process.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import signal
from multiprocessing.connection import Connection
from typing import Any

from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.service.jobs import error_info
from modpkm_cnc.service.pipeline import load_pipeline

log = logging.getLogger("modpkm_cnc.service")


class CheckerUnavailable(ModpkmError):
    """A checker process died twice in a row on one request."""


def _serve_checks(conn: Connection, pipeline_spec: str | None) -> None:
    """Checker process: answer (program_name, text, machine) with None or an error dict."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    pipeline, parent = load_pipeline(pipeline_spec), os.getppid()
    try:  # import the stages now rather than in the first request
        names = pipeline.machines()
        if names:
            pipeline.check_program("warm-up.ngc", "", names[0])
    except ModpkmError:
        pass
    conn.send("ready")
    while os.getppid() == parent:
        if not conn.poll(1.0):
            continue
        try:
            program_name, text, machine = conn.recv()
        except EOFError:
            return
        try:
            pipeline.check_program(program_name, text, machine)
            answer = None
        except Exception as exc:  # noqa: BLE001 - every failure is an answer, never a dead checker
            if not isinstance(exc, ModpkmError):
                log.exception("check of %s", program_name)
            answer = error_info(exc)
        conn.send(answer)


class _Process:
    STARTUP = 120.0  # s a new checker may take to import the stages (not counted in the check's time)

    def __init__(self, ctx: Any, pipeline_spec: str | None) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve_checks, args=(child, pipeline_spec), name="modpkm-check",
                                daemon=True)
        self.proc.start()
        child.close()
        self.ready = False

    def wait_ready(self) -> None:
        if not self.ready:
            if not self.conn.poll(self.STARTUP):
                raise EOFError("the checker did not start")
            self.conn.recv()  # the "ready" message
            self.ready = True

    def kill(self) -> None:
        self.proc.kill()
        self.proc.join(5)
        self.conn.close()


class Checker:
    """``count`` checker processes; :meth:`check` is thread-safe and blocks while all are busy."""

    def __init__(self, pipeline_spec: str | None, count: int = 1, timeout: float = 30.0) -> None:
        self.pipeline_spec, self.timeout = pipeline_spec, timeout
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: queue.Queue[_Process] = queue.Queue()
        for _ in range(max(1, count)):
            self._idle.put(_Process(self._ctx, pipeline_spec))

    def check(self, program_name: str, text: str, machine: str) -> dict[str, Any] | None:
        """None if the program may be queued, else the error (``type``, ``message``, ``line``…)."""
        for _attempt in range(2):
            proc = self._idle.get()
            try:
                proc.wait_ready()
                proc.conn.send((program_name, text, machine))
                if proc.conn.poll(self.timeout):
                    return proc.conn.recv()
                proc.kill()
                proc = _Process(self._ctx, self.pipeline_spec)
                return {"type": "CheckTimeout", "file": program_name,
                        "message": f"{program_name}: checking the program took more than {self.timeout:g} s"}
            except (EOFError, OSError):  # the process died (out of memory, killed): replace it, try again
                proc.kill()
                proc = _Process(self._ctx, self.pipeline_spec)
            finally:
                self._idle.put(proc)
        raise CheckerUnavailable("the program checker is not available; try again later")

    def close(self) -> None:
        while not self._idle.empty():
            self._idle.get_nowait().kill()
